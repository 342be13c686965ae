"""``poclab dataset``: build the procedural shape data set (``synthetic``), one from your own files (``meshes``, in
worker processes or in shards), join shards (``merge``), or describe a data set (``info``)."""

from __future__ import annotations

import argparse
import collections
import time

from poclab.geometry.grid import check_resolution
from poclab.geometry.sdf import SIGN_METHODS

# The greatest common divisor of the presets' tile sizes (16 and 32; a test keeps it so, without importing torch
# here): the models take only resolutions that are multiples of it, so a data set at any other resolution is
# refused before it is built (as `poclab sdf` does).
TILE_SIZE = 16


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("dataset", help="build or inspect the procedural shape data set")
    actions = parser.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)

    build = actions.add_parser("synthetic", help="build (or resume) the procedural data set in a directory")
    build.add_argument("--out", required=True, help="directory to build into (resumed if it holds a partial build)")
    build.add_argument("--count", type=int, default=None, help="number of shapes in all (default: 640)")
    build.add_argument("-r", "--resolution", type=int, default=64,
                       help=f"SDF grid resolution N, a multiple of {TILE_SIZE} (default: 64)")
    build.add_argument("--seed", type=int, default=0, help="data set seed (default: 0)")
    build.add_argument("--categories", default=None, help="comma-separated categories (default: all)")
    build.add_argument("--splits", default="0.8,0.1,0.1", help="train,val,test fractions (default: 0.8,0.1,0.1)")
    build.add_argument("--workers", type=int, default=1,
                       help="processes building shapes at once (default: 1); the files do not depend on it")
    build.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    build.set_defaults(func=_synthetic)

    files = actions.add_parser(
        "meshes", help="build (or update) a data set from a folder of meshes or SDF .npz files",
        description="Build a data set from your own files: every OBJ, PLY, STL, OFF or GLB mesh and every SDF .npz "
                    "(from `poclab sdf`) under SOURCE, one subfolder per category (files directly in SOURCE are "
                    "category 'shape'). Meshes are fitted into the cube and their SDF sampled; rerunning keeps the "
                    "shapes whose file is unchanged. Train on it with `poclab train ... --data OUT`.")
    files.add_argument("source", help="folder holding the meshes or SDF files (searched recursively)")
    files.add_argument("--out", required=True, help="directory to build into (outside SOURCE)")
    files.add_argument("-r", "--resolution", type=int, default=64,
                       help=f"SDF grid resolution N, a multiple of {TILE_SIZE} (default: 64)")
    files.add_argument("--seed", type=int, default=0, help="seed of the train/val/test split (default: 0)")
    files.add_argument("--splits", default="0.8,0.1,0.1", help="train,val,test fractions (default: 0.8,0.1,0.1)")
    files.add_argument("--sign", default="winding", choices=SIGN_METHODS,
                       help="SDF sign: winding (closed meshes, default) or shell (open scans)")
    files.add_argument("--workers", type=int, default=1,
                       help="processes building files at once (default: 1); the files do not depend on it")
    files.add_argument("--shard", metavar="I/N", default=None,
                       help="build only shard I of N (counted from 0; a file's shard is a hash of its path) into "
                            "--out, to join with `poclab dataset merge`")
    files.add_argument("--strict", action="store_true",
                       help="exit with status 1 if any file failed (failures are listed in OUT/failures.json and "
                            "skipped either way)")
    files.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    files.set_defaults(func=_meshes)

    merge = actions.add_parser(
        "merge", help="join the shards of a `meshes --shard I/N` build into one data set",
        description="Join the N shard directories of one `poclab dataset meshes SOURCE --shard I/N` build into a "
                    "data set identical, file for file, to the one-machine build. Rerun it to resume.")
    merge.add_argument("shards", nargs="+", metavar="SHARD_DIR", help="every shard directory of the build")
    merge.add_argument("--out", required=True, help="directory of the data set to write (new, or a previous merge)")
    merge.add_argument("--strict", action="store_true", help="exit with status 1 if any file of the build failed")
    merge.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    merge.set_defaults(func=_merge)

    info = actions.add_parser("info", help="print a data set's settings and shapes per split and category")
    info.add_argument("directory", nargs="?",
                      help="a directory built by `poclab dataset synthetic` or `meshes` (default: the embedded set "
                           "at 64^3, where the commands build it)")
    info.set_defaults(func=_info)


def _splits(text: str) -> tuple[float, ...]:
    from poclab.errors import DatasetError

    try:
        return tuple(float(s) for s in text.split(","))
    except ValueError:
        raise DatasetError(f"--splits {text!r} must be three numbers like 0.8,0.1,0.1") from None


def _summary(root, resolution: int, seconds: float) -> None:
    from poclab.data.dataset import read_index

    per_split = collections.Counter(entry["split"] for entry in read_index(root)["shapes"])
    summary = ", ".join(f"{per_split[s]} {s}" for s in ("train", "val", "test"))
    print(f"{root}: {sum(per_split.values())} shapes at {resolution}^3 ({summary}) in {seconds:.1f} s")


def _synthetic(args: argparse.Namespace) -> int:
    from poclab.data.dataset import DEFAULT_COUNT, build_dataset
    from poclab.data.shapes import CATEGORIES

    resolution = check_resolution(args.resolution, TILE_SIZE)
    splits = _splits(args.splits)
    start = time.perf_counter()
    root = build_dataset(args.out, DEFAULT_COUNT if args.count is None else args.count, resolution=resolution,
                         seed=args.seed, categories=args.categories or CATEGORIES, splits=splits,
                         progress=not args.no_progress, workers=args.workers)
    _summary(root, resolution, time.perf_counter() - start)
    return 0


def _meshes(args: argparse.Namespace) -> int:
    from poclab.data.mesh_dataset import build_mesh_dataset
    from poclab.data.shards import parse_shard

    resolution = check_resolution(args.resolution, TILE_SIZE)
    splits = _splits(args.splits)
    shard = parse_shard(args.shard) if args.shard is not None else None
    start = time.perf_counter()
    root = build_mesh_dataset(args.source, args.out, resolution=resolution, seed=args.seed, splits=splits,
                              sign=args.sign, progress=not args.no_progress, workers=args.workers, shard=shard,
                              skip_failures=True)
    if shard is None:
        _summary(root, resolution, time.perf_counter() - start)
    else:
        _shard_summary(root, time.perf_counter() - start)
    return _failed(root, args.strict)


def _merge(args: argparse.Namespace) -> int:
    from poclab.data.dataset import read_index
    from poclab.data.shards import merge_shards

    start = time.perf_counter()
    root = merge_shards(args.shards, args.out, progress=not args.no_progress)
    _summary(root, read_index(root)["resolution"], time.perf_counter() - start)
    return _failed(root, args.strict)


def _shard_summary(root, seconds: float) -> None:
    from poclab.data.mesh_dataset import read_shard

    index = read_shard(root)
    i, n = index["shard"]["index"], index["shard"]["count"]
    print(f"{root}: shard {i}/{n}, {index['count']} shapes at {index['resolution']}^3 of the {index['sources']} "
          f"source files in {seconds:.1f} s; join all {n} with `poclab dataset merge SHARD_DIR... --out DIR`")


def _failed(root, strict: bool) -> int:
    """Say how many files were skipped; the exit status: 1 if some were and ``strict`` asks, else 0."""
    from pathlib import Path

    from poclab.data.mesh_dataset import FAILURES_FILE, read_failures

    failures = read_failures(root)
    if not failures:
        return 0
    print(f"{len(failures)} file{'s' if len(failures) > 1 else ''} failed (see {Path(root) / FAILURES_FILE})")
    return 1 if strict else 0


def _info(args: argparse.Namespace) -> int:
    from poclab.data.dataset import SPLITS, default_dataset_dir, read_index

    if args.directory is None:  # the embedded set is never built here: say where it would be instead
        args.directory = str(default_dataset_dir(64))
    index = read_index(args.directory)
    state = "complete" if index.get("complete") else f"INCOMPLETE ({len(index['shapes'])} of {index['count']} indexed)"
    print(f"{args.directory}: {index['count']} shapes, {state}")
    origin = "from your files" if index.get("source") else f"generator v{index['generator_version']}"
    print(f"  resolution {index['resolution']}^3, seed {index['seed']}, {origin}, "
          f"sign {index['sdf_sign']}, splits {index['splits']}")
    counts = collections.Counter((e["category"], e["split"]) for e in index["shapes"])
    width = max(len(c) for c in index["categories"])
    print(f"  {'category':<{width}}  " + "  ".join(f"{s:>5}" for s in SPLITS))
    for category in index["categories"]:
        print(f"  {category:<{width}}  " + "  ".join(f"{counts[category, s]:>5}" for s in SPLITS))
    return 0
