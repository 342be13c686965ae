"""``poclab train vae|slt|sampler``: train the P-VAE, the SDF-Latent-Transformer or the flow sampler of a preset.

Examples::

    poclab train vae --preset tiny --out runs/tiny_pvae --max-minutes 240
    poclab train vae --preset tiny --out runs/tiny_pvae --resume          # continue where it stopped
    poclab train slt --preset tiny --vae runs/tiny_pvae/pvae.pt --out runs/tiny_slt
    poclab train slt --preset tiny --vae runs/tiny_pvae/pvae.pt --targets refined --out runs/tiny_slt_ad   # SLT-AD
    poclab train slt --preset tiny --data DIR --init runs/tiny_slt/slt.pt --out runs/tiny_slt_more   # fine-tune
    poclab train slt --sdf-loss-weight 1 --set sdf_inside_weight=10 --set warmup=100   # any other setting
    poclab train sampler --preset tiny --init runs/tiny_slt/slt.pt --out runs/tiny_sampler   # sampled completions
    torchrun --nproc_per_node=2 -m poclab train vae --preset tiny --out runs/ddp   # data parallel

Without ``--data`` the embedded synthetic data set is used (built on first use). ``--data DIR`` takes a data set
directory written by ``poclab dataset synthetic`` (procedural shapes) or ``poclab dataset meshes`` (a folder of
your meshes or SDF .npz files), or such a folder itself: its data set is then built, and kept up to date, in the
cache (``poclab.data.mesh_dataset.dataset_for``).
``--targets refined`` trains SLT-AD (paper appendix A.1): encoder means in, AutoDecoder-refined codes
(``poclab refine``, ``--refine-steps`` Adam steps per shape) as targets, cached in the data set's cache directory
like the means. The refinement dominates the cost: every step runs the P-VAE decoder forward and backward over all
of a shape's tiles, so the paper's 200 steps (appendix E.2) for every training shape take hours on a CPU
(resumable, one cached part per shape; timings in ``docs/performance.md``); the cost grows linearly with
``--refine-steps``. ``--init CKPT`` starts a P-VAE or an SLT from another one's weights (same preset) with a fresh
optimizer and schedule, e.g. to go on learning on a larger data set or with another KL weight; the run records the
checkpoint's SHA-256. An SLT checkpoint with fewer layers than the preset but otherwise the same architecture is
grown to the preset's depth first, its new layers starting as the identity (``poclab.train.depth_growth.grow_depth``),
so that training goes on from the function the shallower SLT learned. ``train sampler`` trains the flow sampler of
sampled completions (``poclab.models.sampler``), starting from the weights of the SLT given by ``--init`` (default:
the shipped one), or going on from a sampler checkpoint given by ``--init``. ``--sdf-loss-weight`` adds the
decoded-SDF term to the SLT's or the sampler's loss (``poclab.train.train_slt.DecodedSDFTerm``).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from poclab.cli.common import data_root, embedded_dataset
from poclab.errors import PoclabError


# Settings with a flag of their own; every other field of the trainer's settings is a --set NAME=VALUE.
OWN_FLAGS = {"steps": "--steps", "batch": "--batch", "lr": "--lr", "seed": "--seed", "max_minutes": "--max-minutes",
             "stop_at": "--stop-at", "surface_tiles": "--surface-tiles", "kl_weight": "--kl-weight",
             "targets": "--targets", "refine": "--targets refined", "init": "--init", "sdf_weight": "--sdf-loss-weight"}
REFINE_SETTINGS = ("refine_steps", "refine_lr", "refine_noise")  # --set names of RefineSettings' steps, lr, noise


def register(subparsers) -> None:
    parser = subparsers.add_parser("train", help="train the P-VAE or the SLT", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    models = parser.add_subparsers(dest="model", metavar="MODEL", required=True)
    for name, helptext in (("vae", "the tile autoencoder (P-VAE)"), ("slt", "the SDF-Latent-Transformer"),
                           ("sampler", "the flow sampler of sampled completions")):
        p = models.add_parser(name, help=f"train {helptext}")
        p.add_argument("--preset", default="tiny", help="model preset: tiny or paper (default tiny)")
        p.add_argument("--data", type=Path,
                       help="data set directory, or a folder of meshes / SDF .npz files (default: the embedded set)")
        p.add_argument("--out", type=Path, help=f"run directory (default runs/<preset>_{name})")
        p.add_argument("--steps", type=int,
                       help="optimizer steps of the whole run (default: 20000 for the P-VAE, the preset's for the "
                            "SLT; with --resume, the run's own)")
        p.add_argument("--batch", type=int, help="global batch size, split over processes (default: the preset's)")
        p.add_argument("--lr", type=float, help="peak learning rate (default: the preset's)")
        p.add_argument("--seed", type=int, default=0, help="seed of initial weights, data order and noise")
        p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
        p.add_argument("--max-minutes", type=float, help="stop cleanly with a checkpoint after this long")
        p.add_argument("--stop-at", type=int, help="stop cleanly with a checkpoint after this many steps of the schedule")
        p.add_argument("--threads", type=int, help="torch CPU threads per process (default: torch's choice)")
        p.add_argument("--quiet", action="store_true", help="no progress bars")
        p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="settings",
                       help="any other training setting, e.g. --set checkpoint_every=250 (repeatable; "
                            "--set help lists them)")
        if name == "vae":
            p.add_argument("--surface-tiles", type=int, default=64, help="random surface tiles per shape (default 64)")
            p.add_argument("--kl-weight", type=float,
                           help="weight of the KL term (default: the preset's, 1e-6); 0 trains a plain autoencoder")
            p.add_argument("--init", type=Path,
                           help="start from the weights of this P-VAE checkpoint (fine-tuning; fresh optimizer)")
        elif name == "sampler":
            p.add_argument("--vae", type=Path, help="trained P-VAE checkpoint (default: the shipped tiny one)")
            p.add_argument("--init", type=Path,
                           help="the SLT checkpoint whose weights the sampler starts from (default: the shipped "
                                "one), or a sampler checkpoint to fine-tune")
        else:
            p.add_argument("--vae", type=Path, help="trained P-VAE checkpoint (default: the shipped tiny one)")
            p.add_argument("--layers", type=int,
                           help="SLT encoder layers (default: the preset's; tiny 6, paper 20)")
            p.add_argument("--targets", choices=("means", "refined"), default="means",
                           help="encoder means (the SLT, default) or refined codes (SLT-AD)")
            p.add_argument("--init", type=Path,
                           help="start from the weights of this SLT checkpoint (fine-tuning; fresh optimizer); "
                                "a shallower one is grown to the preset's depth")
        if name != "vae":
            p.add_argument("--sdf-loss-weight", type=float, default=0.0,
                           help="weight of an extra loss on masked surface tiles decoded by the P-VAE, against "
                                "the shape's SDF (default 0: the latent loss alone; the shipped SLT: 1)")
        p.set_defaults(func={"vae": run_vae, "slt": run_slt, "sampler": run_sampler}[name])


def _setup(args):
    import torch

    from poclab.models.config import ModelConfig

    for flag in ("steps", "batch", "threads", "lr", "max_minutes", "stop_at"):
        value = getattr(args, flag, None)
        if value is not None and not value > 0:
            raise PoclabError(f"--{flag.replace('_', '-')} must be positive, got {value}")
    if getattr(args, "surface_tiles", 0) < 0:
        raise PoclabError(f"--surface-tiles must be >= 0, got {args.surface_tiles}")
    kl_weight = getattr(args, "kl_weight", None)
    if kl_weight is not None and not kl_weight >= 0:
        raise PoclabError(f"--kl-weight must be >= 0, got {kl_weight}")
    if args.threads:
        torch.set_num_threads(args.threads)
    config = ModelConfig.preset(args.preset)
    layers = getattr(args, "layers", None)
    if layers is not None:
        if layers <= 0:
            raise PoclabError(f"--layers must be positive, got {layers}")
        config = replace(config, slt=replace(config.slt, layers=layers))
    return config


def parse_settings(pairs: list[str], settings_class, extra_names: tuple[str, ...] = ()) -> dict:
    """``--set NAME=VALUE`` pairs as {name: value}, each value parsed as its field of ``settings_class`` is typed
    (``extra_names`` are floats or ints parsed likewise); PoclabError for a name that is unknown or has a flag."""
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(settings_class) if f.name not in OWN_FLAGS}
    names = sorted([*fields, *extra_names])
    values: dict = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        name = name.strip().replace("-", "_")
        if name == "help" and not sep:
            raise PoclabError(f"--set takes NAME=VALUE with NAME one of: {', '.join(names)}")
        if name in OWN_FLAGS:
            raise PoclabError(f"--set {name} has a flag of its own; use {OWN_FLAGS[name]}")
        if name not in fields and name not in extra_names or not sep:
            raise PoclabError(f"--set {pair!r}: give NAME=VALUE with NAME one of: {', '.join(names)}")
        annotation = str(fields[name].type) if name in fields else ("int" if name.endswith("steps") else "float")
        values[name] = _parse_value(name, text.strip(), annotation)
        if name.endswith("_every") and not values[name] > 0:
            raise PoclabError(f"--set {name} must be positive, got {values[name]}")
    return values


def _parse_value(name: str, text: str, annotation: str):
    """``text`` as the type of ``annotation`` (a dataclass field's type, as a string): int, float, a pair of floats,
    or None ("none") where the field allows it."""
    if text.lower() == "none" and "None" in annotation:
        return None
    try:
        if annotation.startswith("tuple"):
            return tuple(float(v) for v in text.split(","))
        if annotation.startswith("bool"):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(text)
            return text.lower() in ("true", "1")
        if annotation.startswith("int"):
            return int(text)
        return float(text)
    except ValueError:
        kind = "numbers separated by a comma" if annotation.startswith("tuple") else annotation.split(" ")[0]
        raise PoclabError(f"--set {name}={text}: the value must be {kind}") from None


def _records(args, config):
    """(train, val) record lists of the data set, checked against the preset's resolution."""
    from poclab.data.dataset import open_split

    # the embedded set at the preset's resolution (its own directory per resolution)
    root = data_root(args.data, config.resolution, not args.quiet) if args.data is not None \
        else embedded_dataset(config.resolution, not args.quiet)
    train, val = list(open_split(root, "train", config.resolution)), list(open_split(root, "val", config.resolution))
    return Path(root), train, val


def run_vae(args) -> int:
    from poclab.train.train_vae import VAETrainConfig, check_run, train_vae

    config = _setup(args)
    out = args.out or Path("runs") / f"{config.name}_vae"
    settings = _checked(VAETrainConfig, parse_settings(args.settings, VAETrainConfig),
                        steps=_steps(args, out) or VAETrainConfig.steps, batch=args.batch, lr=args.lr,
                        kl_weight=args.kl_weight, seed=args.seed, surface_tiles=args.surface_tiles,
                        max_minutes=args.max_minutes, stop_at=args.stop_at,
                        init=None if args.init is None else str(args.init))
    check_run(config, out, settings, args.resume)  # a wrong --out, --resume, preset or --init fails before the data
    root, train, val = _records(args, config)
    result = train_vae(config, train, out, settings, val_records=val, cache_dir=root / "cache",
                       resume=args.resume, progress=not args.quiet)
    _report(out, result, "pvae", args.stop_at)
    return 0


def run_slt(args) -> int:
    from poclab.models.checkpoint import default_checkpoint
    from poclab.train.latent_cache import load_frozen_pvae
    from poclab.complete.refine import RefineSettings
    from poclab.train.train_slt import SLTTrainConfig, check_run, train_slt

    config = _setup(args)
    refined = args.targets == "refined"
    given = parse_settings(args.settings, SLTTrainConfig, REFINE_SETTINGS)
    refine_given = {name[len("refine_"):]: given.pop(name) for name in REFINE_SETTINGS if name in given}
    # A setting given for a part of training that is off is refused rather than silently ignored.
    if refine_given and not refined:
        raise PoclabError(f"--set {', '.join('refine_' + k for k in refine_given)} sets up SLT-AD's refined "
                          "targets, which this run does not use; add --targets refined, or drop it")
    _check_sdf_settings(given, args.sdf_loss_weight)
    refine = _checked(RefineSettings, refine_given, seed=args.seed, flag_prefix="--set refine_") if refined else None
    vae = args.vae or default_checkpoint("pvae")
    load_frozen_pvae(vae, config)  # a bad --vae fails here, before any data set is built
    out = args.out or Path("runs") / f"{config.name}_{'slt_ad' if refined else 'slt'}"
    settings = _checked(SLTTrainConfig, given, steps=_steps(args, out), batch=args.batch, lr=args.lr,
                        seed=args.seed, max_minutes=args.max_minutes, stop_at=args.stop_at, targets=args.targets,
                        refine=refine, init=None if args.init is None else str(args.init),
                        sdf_weight=args.sdf_loss_weight)
    check_run(config, vae, out, settings, args.resume)  # likewise (and a bad --init), before the data set
    root, train, _ = _records(args, config)
    result = train_slt(config, train, vae, out, settings, cache_dir=root / "cache", resume=args.resume,
                       progress=not args.quiet)
    _report(out, result, "slt", args.stop_at)
    return 0


def run_sampler(args) -> int:
    from poclab.models.checkpoint import default_checkpoint
    from poclab.train.latent_cache import load_frozen_pvae
    from poclab.train.train_sampler import SamplerTrainConfig, check_run, train_sampler

    config = _setup(args)
    vae = args.vae or default_checkpoint("pvae")
    load_frozen_pvae(vae, config)  # a bad --vae fails here, before any data set is built
    out = args.out or Path("runs") / f"{config.name}_sampler"
    given = parse_settings(args.settings, SamplerTrainConfig)
    _check_sdf_settings(given, args.sdf_loss_weight)
    settings = _checked(SamplerTrainConfig, given, steps=_steps(args, out), batch=args.batch, lr=args.lr,
                        seed=args.seed, max_minutes=args.max_minutes, stop_at=args.stop_at,
                        init=None if args.init is None else str(args.init), sdf_weight=args.sdf_loss_weight)
    check_run(config, vae, out, settings, args.resume)  # a wrong --out, --resume or --init fails before the data
    root, train, _ = _records(args, config)
    result = train_sampler(config, train, vae, out, settings, cache_dir=root / "cache", resume=args.resume,
                           progress=not args.quiet)
    _report(out, result, "sampler", args.stop_at)
    return 0


def _check_sdf_settings(given: dict, sdf_weight: float) -> None:
    """A setting of the decoded-SDF loss given for a run without it is refused rather than silently ignored."""
    sdf_given = [name for name in ("sdf_inside_weight", "sdf_tiles") if name in given]
    if sdf_given and not sdf_weight > 0:
        raise PoclabError(f"--set {', '.join(sdf_given)} sets up the decoded-SDF loss, which this run does not use; "
                          "add --sdf-loss-weight W (e.g. 1), or drop it")


def _is_main_process() -> bool:
    """Rank 0 of a torchrun launch (or a plain run): the one process that speaks."""
    import os

    return int(os.environ.get("RANK", "0")) == 0


def _report(out: Path, result, kind: str, stop_at: int | None = None) -> None:
    if not _is_main_process():
        return
    losses = ", ".join(f"{k} {v:.4g}" for k, v in result.last_logs.items())
    losses = f" ({losses})" if losses else ""  # a run stopped before its first log row has none to show
    if result.finished:
        print(f"trained {kind}: {result.step} steps{losses}; weights in {out / (kind + '.pt')}")
    else:
        again = " and without --stop-at (or with a later one)" if stop_at is not None else ""
        print(f"stopped at step {result.step}{losses}; to continue, rerun the same command with --resume{again}")


def _steps(args, out: Path) -> int | None:
    """``--steps``; on ``--resume`` without it, the run's own (the preset's default would silently lengthen or
    shorten the run and recompute its learning-rate schedule). None leaves it to the preset."""
    import sys

    from poclab.train.run_dir import recorded_settings

    if not args.resume:
        return args.steps
    recorded = recorded_settings(out).get("steps")
    if args.steps is None:
        return recorded
    if recorded is not None and recorded != args.steps and _is_main_process():
        print(f"note: the run was scheduled for {recorded} steps and now goes to {args.steps}; its cosine learning "
              f"rate is recomputed for {args.steps} steps from here on (a warm restart)", file=sys.stderr)
    return args.steps


def _checked(settings_class, given: dict, **flags):
    """``settings_class(**flags, **given)``: the flags' values and the ``--set`` ones, whose type errors become a
    one-line PoclabError."""
    from poclab.errors import ConfigError

    try:
        return settings_class(**flags, **given)
    except (ConfigError, TypeError) as exc:
        raise PoclabError(str(exc)) from None
