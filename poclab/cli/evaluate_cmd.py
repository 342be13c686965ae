"""``poclab evaluate``: the paper's completion table on a split of the data set, with baselines and the paper's rows.

Rows per task: the SLT, "input only" (the given tiles, nothing completed) and "retrieval" (the training shape with
the nearest latents at the given tiles, pasted into the unknown tiles), each followed by the paper's numbers; plus
the P-VAE reconstruction row. Every number is the mean over categories of the per-category means except in the last
column, the median CD over all shapes (a few hard shapes can set a mean CD). Surface metrics
use ``--points`` samples per mesh (default 100k, not the paper's 1M, so that a split runs in minutes on a CPU; at
100k a shape compared with itself scores F1 0.9996 on the test split, while 20k gives only 0.90 and 10k 0.73, so
fewer points measure the sampling, not the shape). ``--keep-given`` says what completions keep of the given tiles
(:data:`poclab.pipelines.complete.KEEP_GIVEN`).

``--slt-ad CKPT`` (an SLT trained with ``poclab train slt --targets refined``) adds the paper's refined-latent
experiment (appendix Table 10): rows SLT-AD, SLT + SLT-AD and SLT-AD + SLT-AD beside the SLT's, with the paper's
numbers of each; its tasks default to Half and Oct, the two the paper ran::

    poclab evaluate --slt-ad                   # the shipped tiny P-VAE, SLT and SLT-AD
    poclab evaluate --vae runs/tiny_pvae/pvae.pt --checkpoint runs/tiny_slt/slt.pt --slt-ad runs/tiny_slt_ad/slt.pt

``--rescue`` adds the row "SLT + rescue": the same SLT with the surface rescue of
:mod:`poclab.pipelines.surface_rescue` (unknown tiles that decode to no surface, committed to the nearest training
tile with surface when that is nearer than ``--rescue-ratio`` times the nearest empty one); its exemplars are the
tiles of the retrieval baseline's training shapes. It is off by default: half the tiles it commits lie where the
shape has none and the others hold little of the missing part, which lowers the Chamfer distance of a completion
that left a part out without restoring the part (F1 does not move; the model card has the measurements).

``--bar`` checks the project's quality bar for the shipped tiny models on the report
(:mod:`poclab.pipelines.quality_bar`: the P-VAE's IoU and F1, the SLT's F1 on Half and R50, and on every task a
lower mean CD and a higher F1 than both baselines), prints one line per check after the table (``quality_bar`` in
the JSON) and exits with status 1 when a measured check is missed, like a failing test::

    poclab evaluate --split test --bar --retrieval-data ~/.cache/poclab/shapes-r64-s0-n6144
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from poclab.atomic import atomic_write, check_writable
from poclab.cli.common import check_output_file, data_root, embedded_dataset, format_json
from poclab.cli.complete_cmd import DEFAULT_RESCUE_RATIO, KEEP_GIVEN, RUNTIME_HELP, RUNTIMES
from poclab.errors import PoclabError
from poclab.geometry.surface_sampling import DEFAULT_POINTS

DEFAULT_TASKS = "half,oct,r25,r50,r75"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="the completion table (IoU, F1, CD, HD, NC, IN, CMP, UHD) with baselines and the paper's numbers",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--checkpoint", type=Path, help="SLT checkpoint (default: the shipped tiny model)")
    parser.add_argument("--vae", type=Path, help="P-VAE checkpoint (default: the shipped tiny model)")
    parser.add_argument("--data", type=Path,
                        help="data set directory, or a folder of meshes / SDF .npz files (default: the embedded set)")
    parser.add_argument("--retrieval-data", type=Path,
                        help="data set whose train split the retrieval baseline searches (default: --data); give "
                             "the SLT's own training set for a like-for-like baseline")
    parser.add_argument("--split", default="test", choices=("train", "val", "test", "all"), help="default: test")
    parser.add_argument("--tasks", help=f"comma-separated tasks (default {DEFAULT_TASKS}; half,oct with --slt-ad)")
    parser.add_argument(
        "--points", type=int, default=DEFAULT_POINTS, help=f"surface samples per mesh (default {DEFAULT_POINTS})"
    )
    parser.add_argument(
        "--keep-given", choices=KEEP_GIVEN, default="sdf",
        help="what completions keep of the given tiles: the input's SDF (default), its latents, or the SLT's output",
    )
    parser.add_argument(
        "--runtime", choices=RUNTIMES, default="torch", help=RUNTIME_HELP,
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the random masks and surface samples")
    parser.add_argument("--limit", type=int,
                        help="evaluate only the first LIMIT shapes of the split (the embedded data set is still "
                             "built whole on first use, about 6-15 min, and the retrieval baseline encodes and "
                             "searches the whole train split once; --no-baselines skips that)")
    parser.add_argument(
        "--slt-ad", type=Path, nargs="?", const=Path("shipped"),
        help="SLT-AD checkpoint (alone: the shipped tiny one): add the rows of its chained variants",
    )
    parser.add_argument("--vae-only", action="store_true", help="only the P-VAE reconstruction row")
    parser.add_argument("--no-baselines", action="store_true", help="leave out the input-only and retrieval rows")
    parser.add_argument("--no-hint", action="store_true",
                        help="run an SLT trained with --retrieval-hint without its hints (as a plain SLT)")
    parser.add_argument("--rescue", action=argparse.BooleanOptionalAction, default=False,
                        help="add the row of the SLT with surface rescue (default: --no-rescue, left out)")
    parser.add_argument("--rescue-ratio", type=float,
                        help=f"the surface rescue's distance ratio (default {DEFAULT_RESCUE_RATIO}; with --rescue)")
    parser.add_argument("--bar", action="store_true",
                        help="also check the project's quality bar for the shipped tiny models (model card, "
                             "'Quality'); exit status 1 when a check is missed")
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of a table")
    parser.add_argument("-o", "--out", type=Path, help="also write the JSON report to this file")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from poclab.data.dataset import open_split
    from poclab.errors import DatasetError
    from poclab.pipelines.baselines import RetrievalIndex
    from poclab.pipelines.cache_keys import dataset_fingerprint
    from poclab.pipelines.complete import Completer
    from poclab.pipelines.evaluate import EvaluationConfig, evaluate
    from poclab.pipelines.quality_bar import check_quality_bar
    from poclab.pipelines.slt_ad import SHIPPED_SLT_AD, VariantCompleter
    from poclab.pipelines.surface_rescue import SurfaceRescue

    if args.limit is not None and args.limit <= 0:
        raise PoclabError(f"--limit must be positive, got {args.limit}")
    if args.vae_only:
        unused = [flag for flag, given in (("--checkpoint", args.checkpoint is not None), ("--rescue", args.rescue),
                                           ("--rescue-ratio", args.rescue_ratio is not None),
                                           ("--retrieval-data", args.retrieval_data is not None),
                                           ("--runtime", args.runtime != "torch")) if given]
        if unused:
            raise PoclabError(f"--vae-only scores the P-VAE's reconstructions alone, without the SLT; drop "
                              f"{' and '.join(unused)}, or drop --vae-only")
    with_rescue = args.rescue and not args.vae_only
    # None means "not given": a ratio for a rescue row that will not be scored is refused, the default value too.
    if args.rescue_ratio is not None and not with_rescue:
        raise PoclabError("--rescue-ratio sets up the row of the SLT with surface rescue; add --rescue, or drop "
                          "--rescue-ratio")
    rescue_ratio = DEFAULT_RESCUE_RATIO if args.rescue_ratio is None else args.rescue_ratio
    if not rescue_ratio > 0:
        raise PoclabError(f"--rescue-ratio must be positive, got {rescue_ratio}")
    if args.out is not None:
        check_output_file(args.out, "eval.json")
        check_writable(args.out)  # now, not after the evaluation
    if args.vae_only and (args.slt_ad is not None or args.tasks is not None):
        raise PoclabError("--vae-only scores the P-VAE's reconstructions alone; drop --slt-ad and --tasks, "
                          "or drop --vae-only")
    if args.vae_only and args.no_hint:
        raise PoclabError("--vae-only scores the P-VAE's reconstructions alone and runs no SLT; drop --no-hint")
    task_list = args.tasks if args.tasks is not None else ("half,oct" if args.slt_ad else DEFAULT_TASKS)
    tasks = () if args.vae_only else tuple(t.strip().lower() for t in task_list.split(",") if t.strip())
    if not args.vae_only and not tasks:
        raise PoclabError(f"--tasks names no task; give some of {DEFAULT_TASKS}")
    repeated = sorted({t for t in tasks if tasks.count(t) > 1})
    if repeated:
        raise PoclabError(f"--tasks names {', '.join(repeated)} more than once; give each task once")
    config = EvaluationConfig(
        tasks=tasks, points=args.points, seed=args.seed, slt=not args.vae_only,
        baselines=not (args.vae_only or args.no_baselines),
    )
    if args.vae_only:
        import torch

        from poclab.models.checkpoint import default_checkpoint, load_checkpoint
        from poclab.models.slt import SLT

        pvae = load_checkpoint(args.vae or default_checkpoint("pvae"), "pvae")
        # The reconstruction row never runs the SLT, so none needs to be trained or shipped for it; on the meta
        # device it holds no memory (the paper preset's would be 2 GB of random weights).
        with torch.device("meta"):
            placeholder = SLT(pvae.config.slt)
        completer = Completer(pvae.model, placeholder, pvae.config, pvae.path)
    variants = None
    if args.slt_ad is not None:  # (never with --vae-only: refused above)
        slt_ad = SHIPPED_SLT_AD if args.slt_ad == Path("shipped") else args.slt_ad
        variants = VariantCompleter.from_checkpoints(args.vae, args.checkpoint, slt_ad, args.keep_given, args.runtime)
        completer = variants.slt  # its plain SLT's completer: the models are loaded once
    elif not args.vae_only:
        completer = Completer.from_checkpoints(args.vae, args.checkpoint, keep_given=args.keep_given,
                                               runtime=args.runtime)
    if args.no_hint and not completer.takes_hint:
        raise PoclabError("--no-hint runs an SLT trained with --retrieval-hint without its hints, and this SLT takes "
                          "none; drop --no-hint")
    hinted = not args.vae_only and completer.takes_hint and not args.no_hint
    # the hints need the torch runtime, and SLT-AD's chained rows the plain SLT: there it runs without them
    without = [why for why, on in (("the SLT-AD rows chain the plain SLT", variants is not None),
                                   (f"hints run on the torch runtime, not {args.runtime}", args.runtime != "torch"))
               if on]
    if hinted and without:
        print(f"note: this SLT can read retrieval hints, but {' and '.join(without)}: it runs without them here",
              file=sys.stderr)
        hinted = False
    if args.retrieval_data is not None and args.no_baselines and not (with_rescue or hinted):
        raise PoclabError("--retrieval-data names the training shapes of the retrieval baseline and the surface "
                          "rescue, and neither is scored here; drop it, or score one of them (no --no-baselines, "
                          "or --rescue)")
    resolution = completer.config.resolution
    root = data_root(args.data, resolution) if args.data is not None else embedded_dataset(resolution)
    records = list(open_split(root, args.split, completer.config.resolution))[: args.limit]
    if not records:
        raise DatasetError(f"the {args.split} split of {root} holds no shapes; pick another --split or --data")

    index, rescue, pool = None, None, []
    pool_root = data_root(args.retrieval_data, resolution) if args.retrieval_data else root
    if config.baselines or with_rescue or hinted:
        pool = list(open_split(pool_root, "train", completer.config.resolution))
        if not pool:
            rows = [(n, fix) for n, fix, on in (("the retrieval baseline", "--no-baselines", config.baselines),
                                                 ("the surface rescue", "drop --rescue", with_rescue),
                                                 ("the SLT's retrieval hint", "--checkpoint a plain SLT", hinted))
                    if on]
            needs = " and ".join(n for n, _ in rows)
            raise DatasetError(f"the train split of {pool_root} holds no shapes for {needs}; "
                               "pass --retrieval-data with a data set that has training shapes, or leave "
                               f"{'them' if len(rows) > 1 else 'it'} out ({', '.join(fix for _, fix in rows)})")
        fingerprint = dataset_fingerprint(pool)  # hashes every shape: once, for the note and the cache
        _note_other_training_set(args.checkpoint, fingerprint, len(pool), pool_root)
        # The same cache directory as `poclab train slt`, so the latents the SLT trained on are reused.
        cache = pool_root / "cache"
        if config.baselines or hinted:
            index = RetrievalIndex.from_latent_cache(completer, pool, cache, data_fingerprint=fingerprint)
        if hinted:  # the SLT's hints are the retrieval baseline's picks, from the same index
            completer = completer.with_hints(index)
            print(f"note: this SLT reads retrieval hints (not the paper's model): the tokens of the nearest of the "
                  f"{len(pool)} training shapes of {pool_root}, the retrieval baseline's pick", file=sys.stderr)
        if with_rescue and index is not None:  # the same latents: read the cache once (645 MB for 4917 shapes)
            rescue = SurfaceRescue.from_training_shapes(index.tokens, (r.sdf for r in pool),
                                                        completer.config.tile_size, rescue_ratio)
        elif with_rescue:
            rescue = SurfaceRescue.from_latent_cache(completer, pool, cache, rescue_ratio,
                                                     data_fingerprint=fingerprint)
    report = evaluate(completer, records, config, retrieval_index=index if config.baselines else None,
                      slt_ad=variants, rescue=rescue)

    payload = report.to_json() | {
        "split": args.split, "data": str(root), "preset": completer.config.name, "keep_given": completer.keep_given,
        "runtime": completer.runtime,
        "retrieval_data": str(pool_root) if config.baselines else None, "retrieval_shapes": len(pool),
        "rescue_data": str(pool_root) if with_rescue else None,
        "hint_data": str(pool_root) if hinted else None,
        "rescue_ratio": rescue_ratio if with_rescue else None,
    }
    searched = len(pool) if config.baselines and index is not None else None
    bar = check_quality_bar(report.rows, searched) if args.bar else None
    if bar is not None:
        payload["quality_bar"] = bar.to_json()
    text = report.format_table() if bar is None else f"{report.format_table()}\n\n{bar.format()}"
    # printed first: should the file still fail to be written (a full disk), the report is not lost
    print(format_json(payload) if args.json else text, flush=True)
    if args.out is not None:
        _write_json_atomic(args.out, payload)
    if bar is not None and bar.missed:
        print(f"poclab evaluate: {bar.summary()}", file=sys.stderr)
        return 1
    return 0


def _note_other_training_set(slt_checkpoint: Path | None, fingerprint: str, count: int, pool_root: Path) -> None:
    """Say so on stderr when the retrieval pool (``fingerprint``, ``count`` shapes) is not what the SLT learned from."""
    from poclab.models.checkpoint import default_checkpoint, read_checkpoint

    extra = read_checkpoint(slt_checkpoint or default_checkpoint("slt")).get("extra") or {}
    learned = extra.get("train_data_sha256")
    if learned is not None and learned != fingerprint:
        if extra.get("train_shapes") == count:  # e.g. the same generator's set, rebuilt elsewhere
            how = "as many as the SLT learned from, but not the same bytes (other shapes, or a rebuild of them)"
        else:
            how = f"while the SLT learned from {extra.get('train_shapes')}"
        print(f"note: retrieval searches the {count} training shapes of {pool_root}, {how}; pass --retrieval-data "
              "with the SLT's own training set for a like-for-like baseline", file=sys.stderr)


def _write_json_atomic(path: Path, payload: dict) -> None:
    atomic_write(path, lambda handle: handle.write(format_json(payload).encode()))
