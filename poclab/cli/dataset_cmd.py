"""``poclab dataset``: build the procedural shape data set (``synthetic``) or describe one (``info``)."""

from __future__ import annotations

import argparse
import collections
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("dataset", help="build or inspect the procedural shape data set")
    actions = parser.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)

    build = actions.add_parser("synthetic", help="build (or resume) the procedural data set in a directory")
    build.add_argument("--out", required=True, help="directory to build into (resumed if it holds a partial build)")
    build.add_argument("--count", type=int, default=None, help="number of shapes in all (default: 640)")
    build.add_argument("-r", "--resolution", type=int, default=64, help="SDF grid resolution N (default: 64)")
    build.add_argument("--seed", type=int, default=0, help="data set seed (default: 0)")
    build.add_argument("--categories", default=None, help="comma-separated categories (default: all)")
    build.add_argument("--splits", default="0.8,0.1,0.1", help="train,val,test fractions (default: 0.8,0.1,0.1)")
    build.add_argument("--workers", type=int, default=1,
                       help="processes building shapes at once (default: 1); the files do not depend on it")
    build.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    build.set_defaults(func=_synthetic)

    info = actions.add_parser("info", help="print a data set's settings and shapes per split and category")
    info.add_argument("directory", help="a directory built by `poclab dataset synthetic`")
    info.set_defaults(func=_info)


def _synthetic(args: argparse.Namespace) -> int:
    from poclab.data.dataset import DEFAULT_COUNT, build_dataset, read_index
    from poclab.data.shapes import CATEGORIES
    from poclab.errors import DatasetError

    try:
        splits = tuple(float(s) for s in args.splits.split(","))
    except ValueError:
        raise DatasetError(f"--splits {args.splits!r} must be three numbers like 0.8,0.1,0.1") from None
    start = time.perf_counter()
    root = build_dataset(args.out, DEFAULT_COUNT if args.count is None else args.count, resolution=args.resolution,
                         seed=args.seed, categories=args.categories or CATEGORIES, splits=splits,
                         progress=not args.no_progress, workers=args.workers)
    per_split = collections.Counter(entry["split"] for entry in read_index(root)["shapes"])
    summary = ", ".join(f"{per_split[s]} {s}" for s in ("train", "val", "test"))
    print(f"{root}: {sum(per_split.values())} shapes at {args.resolution}^3 ({summary}) "
          f"in {time.perf_counter() - start:.1f} s")
    return 0


def _info(args: argparse.Namespace) -> int:
    from poclab.data.dataset import SPLITS, read_index

    index = read_index(args.directory)
    state = "complete" if index.get("complete") else f"INCOMPLETE ({len(index['shapes'])} of {index['count']} indexed)"
    print(f"{args.directory}: {index['count']} shapes, {state}")
    print(f"  resolution {index['resolution']}^3, seed {index['seed']}, generator v{index['generator_version']}, "
          f"sign {index['sdf_sign']}, splits {index['splits']}")
    counts = collections.Counter((e["category"], e["split"]) for e in index["shapes"])
    width = max(len(c) for c in index["categories"])
    print(f"  {'category':<{width}}  " + "  ".join(f"{s:>5}" for s in SPLITS))
    for category in index["categories"]:
        print(f"  {category:<{width}}  " + "  ".join(f"{counts[category, s]:>5}" for s in SPLITS))
    return 0
