"""``poclab evaluate``: the paper's completion table on a split of the data set, with baselines and the paper's rows.

Rows per task: the SLT, "input only" (the given tiles, nothing completed) and "retrieval" (the training shape with
the nearest latents at the given tiles, pasted into the unknown tiles), each followed by the paper's numbers; plus
the P-VAE reconstruction row. Every number is the mean over categories of the per-category means except in the last
column, the median CD over all shapes (a few hard shapes can set a mean CD). The paper's rows are its Table 2
(completion) and Table 4 (P-VAE). Surface metrics use ``--points`` samples per mesh (default 100k, not the paper's
1M of appendix B, so that a split runs in minutes on a CPU). Far fewer points measure the sampling rather than the
shape: the gaps between samples approach the F1 threshold, and even a shape compared with itself loses F1
(``docs/metrics.md``). ``--keep-given`` says what completions keep of the given tiles
(:data:`poclab.complete.completer.KEEP_GIVEN`).

``--slt-ad CKPT`` (an SLT trained with ``poclab train slt --targets refined``) adds the paper's refined-latent
experiment (paper appendix A.1, Table 5): rows SLT-AD, SLT + SLT-AD and SLT-AD + SLT-AD beside the SLT's, with the
paper's numbers of each; its tasks default to Half and Oct, the two the paper ran::

    poclab evaluate --slt-ad                   # the shipped tiny P-VAE, SLT and SLT-AD
    poclab evaluate --vae runs/tiny_pvae/pvae.pt --checkpoint runs/tiny_slt/slt.pt --slt-ad runs/tiny_slt_ad/slt.pt

``--samples K`` adds the rows of sampled completions (``poclab.evaluate.sampled_rows``): ``sampler`` (one sample
per shape, with ``tmd``, the diversity of its K samples), ``sampler best of K`` and ``retrieval best of K`` (the K
training shapes nearest at the given tiles), each the one with the lowest CD of its K; ``--bar`` then checks the
sampler's bar too. ``--temperature``, ``--flow-steps`` and ``--oversample`` change how the samples are drawn (the
defaults are the shipped sampler's; the model card says how they were chosen).

``--bar`` checks the project's quality bar for the shipped tiny models on the report
(:mod:`poclab.evaluate.quality_bar`: the P-VAE's IoU and F1, the SLT's F1 on Half and R50, and on every task a
lower mean CD and a higher F1 than both baselines), prints one line per check after the table (``quality_bar`` in
the JSON) and exits with status 1 when a measured check is missed, like a failing test::

    poclab evaluate --split test --bar --retrieval-data ~/.cache/poclab/shapes-r64-s0-n6144
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from poclab.atomic import atomic_write, check_writable
from poclab.cli.common import (
    add_sampling_arguments, check_output_file, check_sampling_arguments, data_root, embedded_dataset, format_json,
    neighbour_index, sampling_settings,
)
from poclab.cli.complete_cmd import KEEP_GIVEN, RUNTIME_HELP, RUNTIMES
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
                             "built whole on first use, and the retrieval baseline encodes and searches the whole "
                             "train split once; --no-baselines skips that)")
    parser.add_argument(
        "--slt-ad", type=Path, nargs="?", const=Path("shipped"),
        help="SLT-AD checkpoint (alone: the shipped tiny one): add the rows of its chained variants",
    )
    parser.add_argument("--samples", type=int, metavar="K",
                        help="add the rows of K sampled completions per shape and task (sampler, sampler best of K, "
                             "retrieval best of K; TMD in the sampler's row)")
    parser.add_argument("--sampler", type=Path, help="flow sampler checkpoint (default: the shipped tiny model)")
    add_sampling_arguments(parser)
    parser.add_argument("--vae-only", action="store_true", help="only the P-VAE reconstruction row")
    parser.add_argument("--no-baselines", action="store_true", help="leave out the input-only and retrieval rows")
    parser.add_argument("--bar", action="store_true",
                        help="also check the project's quality bar for the shipped tiny models (model card, "
                             "'Quality'); exit status 1 when a check is missed")
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of a table")
    parser.add_argument("-o", "--out", type=Path, help="also write the JSON report to this file")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from poclab.complete.retrieval_index import RetrievalIndex
    from poclab.data.dataset import open_split
    from poclab.errors import DatasetError
    from poclab.complete.completer import Completer
    from poclab.evaluate.evaluation import EvaluationConfig, evaluate
    from poclab.evaluate.quality_bar import check_quality_bar
    from poclab.complete.slt_ad import SHIPPED_SLT_AD, VariantCompleter

    if args.limit is not None and args.limit <= 0:
        raise PoclabError(f"--limit must be positive, got {args.limit}")
    if args.vae_only:
        unused = [flag for flag, given in (("--checkpoint", args.checkpoint is not None),
                                           ("--retrieval-data", args.retrieval_data is not None),
                                           ("--runtime", args.runtime != "torch")) if given]
        if unused:
            raise PoclabError(f"--vae-only scores the P-VAE's reconstructions alone, without the SLT; drop "
                              f"{' and '.join(unused)}, or drop --vae-only")
    if args.out is not None:
        check_output_file(args.out, "eval.json")
        check_writable(args.out)  # now, not after the evaluation
    if args.vae_only and (args.slt_ad is not None or args.tasks is not None):
        raise PoclabError("--vae-only scores the P-VAE's reconstructions alone; drop --slt-ad and --tasks, "
                          "or drop --vae-only")
    task_list = args.tasks if args.tasks is not None else ("half,oct" if args.slt_ad else DEFAULT_TASKS)
    tasks = () if args.vae_only else tuple(t.strip().lower() for t in task_list.split(",") if t.strip())
    if not args.vae_only and not tasks:
        raise PoclabError(f"--tasks names no task; give some of {DEFAULT_TASKS}")
    repeated = sorted({t for t in tasks if tasks.count(t) > 1})
    if repeated:
        raise PoclabError(f"--tasks names {', '.join(repeated)} more than once; give each task once")
    if args.samples is not None and (args.samples < 1 or args.vae_only):
        raise PoclabError(f"--samples must be a positive number of samples, got {args.samples}" if args.samples < 1
                          else "--vae-only scores the P-VAE alone; drop --samples, or drop --vae-only")
    check_sampling_arguments(args)
    config = EvaluationConfig(
        tasks=tasks, points=args.points, seed=args.seed, slt=not args.vae_only,
        baselines=not (args.vae_only or args.no_baselines), samples=args.samples or 0,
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
    if args.retrieval_data is not None and args.no_baselines:
        raise PoclabError("--retrieval-data names the training shapes of the retrieval baseline, which --no-baselines "
                          "leaves out; drop one of them")
    resolution = completer.config.resolution
    root = data_root(args.data, resolution) if args.data is not None else embedded_dataset(resolution)
    records = list(open_split(root, args.split, completer.config.resolution))[: args.limit]
    if not records:
        raise DatasetError(f"the {args.split} split of {root} holds no shapes; pick another --split or --data")

    index = None
    pool_root = data_root(args.retrieval_data, resolution) if args.retrieval_data else root
    if config.baselines:
        # The same cache directory as `poclab train slt`, so the latents the SLT trained on are reused.
        index = RetrievalIndex.from_training_split(
            completer, pool_root, fix="the retrieval baseline needs them: pass --retrieval-data with a data set that "
                                      "has training shapes, or --no-baselines")
        _note_other_training_set(args.checkpoint, index.data_fingerprint, len(index.shape_ids), pool_root)
    sampled = None
    if args.samples is not None:
        from poclab.complete.sampling import SampledCompleter, check_sample_count

        check_sample_count(args.samples, resolution)
        neighbours = None
        if args.neighbours is not None:
            neighbour_root = data_root(args.neighbours, resolution)
            neighbours = index if index is not None and neighbour_root == pool_root else (
                neighbour_index(completer, neighbour_root))
        sampled = SampledCompleter.over(completer, args.sampler, sampling_settings(args), neighbours)
    report = evaluate(completer, records, config, retrieval_index=index, slt_ad=variants, sampled=sampled)

    searched = None if index is None else len(index.shape_ids)  # an index exists only with the baselines
    payload = report.to_json() | {
        "split": args.split, "data": str(root), "preset": completer.config.name, "keep_given": completer.keep_given,
        "runtime": completer.runtime,
        "sampling": None if sampled is None else sampled.report(),
        "retrieval_data": str(pool_root) if config.baselines else None,
        "retrieval_shapes": searched or 0,
    }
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
