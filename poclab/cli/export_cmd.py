"""``poclab export``: turn a training checkpoint into a weights-only file to ship or share; ``poclab import-weights``:
turn a checkpoint of the authors' public code into a poclab one (``docs/import_weights.md``).

The output keeps the model's config, kind, step and training settings (so it loads with ``--checkpoint`` like
any other) and drops the optimizer state, which is most of a training checkpoint's size. ``--half`` stores the
weights as float16; loading copies them into the float32 model, so inference still runs in float32.
An exported file is meant to travel, so the training record keeps only the file name of the ``--init``
checkpoint, not the directories of the machine that trained it (``init_sha256`` identifies its bytes).
"""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("export", help="write the weights of a training checkpoint without optimizer state")
    p.add_argument("checkpoint", help="a checkpoint.pt written by `poclab train`")
    p.add_argument("-o", "--out", required=True, help="output .pt file")
    p.add_argument("--half", action="store_true",
                   help="store floating-point weights as float16 (half the size; loaded back into float32)")
    p.set_defaults(func=run)

    q = sub.add_parser(
        "import-weights", help="map a P-VAE or SLT checkpoint of the authors' code into the paper preset",
        description="Map a P-VAE or SLT checkpoint of the authors' public code (a Lightning .ckpt, read without "
                    "running code) into a poclab checkpoint of the paper preset, which complete and evaluate take "
                    "with --checkpoint / --vae. A file whose keys or shapes do not fit gets one line naming the first "
                    "that does not; see docs/import_weights.md.")
    q.add_argument("file", help="the authors' checkpoint (.ckpt or .pt)")
    q.add_argument("--kind", required=True, choices=("pvae", "slt"), help="which of their models the file holds")
    q.add_argument("-o", "--out", required=True, help="output .pt file")
    q.add_argument("--vae", default=None,
                   help="for --kind slt: the poclab P-VAE checkpoint the SLT reads; its SHA-256 is recorded and "
                        "checked by complete (default: none recorded)")
    q.set_defaults(func=run_import)


def run_import(args) -> int:
    from poclab.models.checkpoint import read_checkpoint
    from poclab.models.import_weights import import_weights

    check_output(Path(args.file), Path(args.out))
    out = import_weights(args.file, args.kind, args.out, vae=args.vae)
    payload = read_checkpoint(out, mmap=True)
    size = out.stat().st_size / 1e6
    print(f"{out}: {args.kind} of preset {payload['preset']!r} imported from {Path(args.file).name}, "
          f"{len(payload['model'])} tensors, {size:.1f} MB")
    return 0


def run(args) -> int:
    from poclab.models.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint

    check_output(Path(args.checkpoint), Path(args.out))
    kind = read_checkpoint(args.checkpoint)["kind"]
    ckpt = load_checkpoint(args.checkpoint, kind)  # rebuilds the model, so a damaged file fails here
    extra = {**shareable(ckpt.extra), "exported_from_step": ckpt.step,
             "stored_dtype": "float16" if args.half else "float32"}
    model = ckpt.model.half() if args.half else ckpt.model  # integer buffers (BatchNorm counters) stay as they are
    out = save_checkpoint(Path(args.out), model, ckpt.config, kind, ckpt.step, None, extra)
    size = out.stat().st_size / 1e6
    print(f"{out}: {kind} of preset {ckpt.config.name!r} at step {ckpt.step}, {size:.1f} MB")
    return 0


def check_output(source: Path, out: Path) -> None:
    """PoclabError for an output that would destroy what it is made from, or that is no file name.

    A weights-only file in place of a run's ``checkpoint.pt`` leaves the run without its optimizer state: it can
    no longer be resumed exactly (``RunDir`` refuses it), so neither the input itself nor that name in a run
    directory (one holding a checkpoint or a loss log) is written over.
    """
    from poclab.cli.common import check_output_file
    from poclab.errors import PoclabError
    from poclab.train.run_dir import CHECKPOINT_NAME

    check_output_file(out, "exported.pt")
    if out.suffix.lower() != ".pt":  # every poclab command that reads weights looks for a torch .pt file
        raise PoclabError(f"-o {out}: exported weights are a torch file; give a name ending in .pt, e.g. "
                          f"-o {out.with_suffix('.pt')}")
    if out.resolve() == source.resolve():
        raise PoclabError(f"-o {out} is the checkpoint being exported; write the weights to another file, "
                          f"e.g. -o {out.with_name(out.stem + '-weights.pt')}")
    if out.name == CHECKPOINT_NAME and (out.exists() or (out.parent / "log.csv").is_file()):
        raise PoclabError(f"-o {out} is the resumable checkpoint of a run, which weights alone would replace; "
                          f"write them to another file, e.g. -o {out.with_name('exported.pt')}")


def shareable(extra: dict) -> dict:
    """``extra`` with the ``--init`` path of its training settings reduced to the file name."""
    from poclab.train.run_dir import portable_settings

    train = extra.get("train")
    if not isinstance(train, dict):
        return dict(extra)
    return {**extra, "train": portable_settings(train)}
