"""``poclab complete MESH_OR_SDF --task TASK -o OUT.obj``: complete a shape from part of its tiles.

The input (a mesh, normalized into the cube, or an SDF ``.npz`` at the model's resolution) is the whole shape; the
task's mask hides some of its tiles (known-empty tiles count as given) and the SLT completes them. Because the whole
shape is at hand, it is also the ground truth: the metrics of the completion are reported unless ``--no-metrics``.
The mesh is written in cube coordinates, or in the input mesh's coordinates with ``--world``.

``--rescue`` adds the surface rescue of :mod:`poclab.pipelines.surface_rescue` after the SLT: unknown tiles that
decode to no surface are committed to the nearest training tile with surface, when that is nearer than
``--rescue-ratio`` times the nearest empty one. Its exemplars are the tiles of the train split of ``--rescue-data``
(default: the embedded set, built on first use), encoded once into its latent cache.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from poclab.cli.common import check_has_surface, finite_or_none, format_json, format_metric
from poclab.errors import DatasetError, PoclabError, SDFError
from poclab.geometry.metrics import MetricConfig, compute_metrics
from poclab.geometry.sdf import SIGN_METHODS
from poclab.geometry.surface_sampling import DEFAULT_POINTS

TASK_NAMES = ("half", "oct", "r25", "r50", "r75")  # poclab.models.masks.TASKS, lower-cased
KEEP_GIVEN = ("sdf", "latents", "predicted")  # poclab.pipelines.complete.KEEP_GIVEN (a test keeps them equal)
DEFAULT_RESCUE_RATIO = 1.2  # poclab.pipelines.surface_rescue.DEFAULT_RATIO (the same test)
RUNTIMES = ("torch", "onnx", "onnx-int8")  # poclab.pipelines.onnx_runtime.RUNTIMES (the same test)
RUNTIME_HELP = ("engine of the SLT's forward pass: torch (default), onnx (ONNX Runtime, the same outputs) or onnx-int8 "
                "(its weight products in 8-bit integers: faster, outputs close but not the same); onnx* need the onnx "
                "extra")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "complete",
        help="complete a shape from the tiles of an evaluation task (half, oct, r25, r50, r75)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("input", type=Path, help="the shape: a mesh file or an SDF .npz at the model's resolution")
    parser.add_argument("--task", required=True, type=str.lower, choices=TASK_NAMES, help="which tiles are given")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random tasks r25/r50/r75 (default 0)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="output mesh (.obj, .ply, .stl, .off, .glb)")
    parser.add_argument("--checkpoint", type=Path, help="SLT checkpoint (default: the shipped tiny model)")
    parser.add_argument("--vae", type=Path, help="P-VAE checkpoint (default: the shipped tiny model)")
    parser.add_argument("--sign", choices=SIGN_METHODS, default="winding",
                        help="SDF sign method for mesh inputs (default winding)")
    parser.add_argument("--world", action="store_true", help="write the mesh in the input mesh's coordinates")
    parser.add_argument("--points", type=int, default=DEFAULT_POINTS,
                        help=f"surface samples per mesh for metrics (default {DEFAULT_POINTS})")
    parser.add_argument("--no-metrics", action="store_true", help="skip scoring against the input shape")
    parser.add_argument(
        "--keep-given", choices=KEEP_GIVEN, default="sdf",
        help="what the completion keeps of the given tiles: the input's SDF (default), its latents, or the SLT's output",
    )
    parser.add_argument(
        "--runtime", choices=RUNTIMES, default="torch",
        help=RUNTIME_HELP,
    )
    parser.add_argument("--rescue", action="store_true",
                        help="commit unknown tiles that decode to no surface to the nearest training tile with surface")
    parser.add_argument("--rescue-data", type=Path,
                        help="data set whose train split gives the rescue's tiles (default: the embedded set)")
    parser.add_argument("--rescue-ratio", type=float,
                        help=f"the rescue's distance ratio (default {DEFAULT_RESCUE_RATIO}; only with --rescue)")
    parser.add_argument("--hint-data", type=Path,
                        help="for an SLT trained with --retrieval-hint: data set whose train split its retrieval "
                             "hints come from (default: no hint, the SLT completes as a plain one)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Imported here so that `poclab --help` does not load torch.
    from poclab.geometry.mesh_io import check_mesh_path, save_mesh
    from poclab.models.masks import task_mask
    from poclab.pipelines.complete import Completer
    from poclab.pipelines.shape_input import load_shape_grid, partial_mesh, surface_mesh

    check_mesh_path(args.out)  # before the work, not after it
    metric_config = None if args.no_metrics else MetricConfig(points=args.points, seed=args.seed)  # checks --points
    # None means "not given", so that even the default value, given without --rescue, is refused.
    if (args.rescue_data is not None or args.rescue_ratio is not None) and not args.rescue:
        raise PoclabError("--rescue-data and --rescue-ratio set up the surface rescue; add --rescue, or drop them")
    rescue_ratio = DEFAULT_RESCUE_RATIO if args.rescue_ratio is None else args.rescue_ratio
    if not rescue_ratio > 0:
        raise PoclabError(f"--rescue-ratio must be positive, got {rescue_ratio}")

    completer = Completer.from_checkpoints(args.vae, args.checkpoint, keep_given=args.keep_given,
                                           runtime=args.runtime)
    if args.hint_data is not None and not completer.takes_hint:
        raise PoclabError("--hint-data gives retrieval hints to an SLT trained with --retrieval-hint, and this SLT "
                          "takes none; drop --hint-data, or pass such an SLT with --checkpoint")
    if args.hint_data is not None:
        completer.check_hints_usable()  # before the index, which may take minutes to read
        completer = completer.with_hints(_hints(completer, args.hint_data))
    elif completer.takes_hint:
        print("note: this SLT was trained to read retrieval hints and completes without them here; --hint-data DIR "
              "gives it the training shapes of DIR to retrieve them from", file=sys.stderr)
    if args.rescue:
        completer = completer.with_rescue(_rescue(completer, args.rescue_data, rescue_ratio))
    shape = load_shape_grid(args.input, completer.config.resolution, sign=args.sign)
    if args.world and shape.normalization is None:
        raise SDFError(f"{args.input}: stores no normalization (center, scale), so --world cannot apply; drop --world")
    if not args.no_metrics:
        check_has_surface(shape.sdf, args.input, args.sign, "--no-metrics to complete it without scores")
    result = completer.complete(shape.sdf, task_mask(args.task, completer.tiles_per_axis, args.seed))

    metrics = None
    if not args.no_metrics:
        gt_mesh = surface_mesh(shape.sdf)
        partial = partial_mesh(gt_mesh, result.mask, completer.tiles_per_axis)
        metrics = compute_metrics(result.mesh, gt_mesh, partial, result.sdf, shape.sdf, metric_config)

    mesh = result.mesh
    if len(mesh.faces) == 0:
        raise SDFError(
            f"the completion of {args.input} has no surface (its SDF has no zero crossing), so there is no mesh to "
            "write; check that the checkpoints are trained"
        )
    if args.world:
        mesh = mesh.copy()
        mesh.vertices = shape.normalization.invert(mesh.vertices)
    save_mesh(mesh, args.out)

    report = {
        "input": str(args.input),
        "output": str(args.out),
        "task": args.task,
        "seed": args.seed,
        "preset": completer.config.name,
        "runtime": completer.runtime,
        "resolution": completer.config.resolution,
        "tiles": completer.config.n_tokens,
        "given_tiles": list(result.given),
        "rescue_ratio": rescue_ratio if args.rescue else None,
        "rescued_tiles": list(result.rescued),
        "hint_shapes": None if completer.hints is None else len(completer.hints.shape_ids),
        "timings_ms": result.timings,
        "warnings": list(result.warnings),
        "metrics": None if metrics is None else {k: finite_or_none(v) for k, v in metrics.items()},
        "faces": int(len(mesh.faces)),
    }
    if args.json:
        print(format_json(report))
        return 0
    print(
        f"completed {args.input} ({args.task}: {len(result.given)} of {completer.config.n_tokens} tiles given) "
        f"-> {args.out}, {len(mesh.faces)} faces, {result.timings['total']:.0f} ms"
    )
    if args.rescue:
        print(f"  surface rescue: {len(result.rescued)} tile(s) committed to training tiles with surface")
    for note in result.warnings:
        print(f"warning: {note}")
    if metrics is not None:
        print("  ".join(f"{k.upper()} {format_metric(v)}" for k, v in metrics.items() if v is not None))
    return 0


def _rescue(completer, data: Path | None, ratio: float):
    """The surface rescue over the train split of ``data`` (None: the embedded set, built first if need be)."""
    from poclab.cli.common import data_root, embedded_dataset
    from poclab.data.dataset import open_split
    from poclab.pipelines.surface_rescue import SurfaceRescue

    resolution = completer.config.resolution
    root = data_root(data, resolution) if data is not None else embedded_dataset(resolution)
    # Reading every training shape and its latents takes seconds (more for a large set): say what is going on.
    print(f"surface rescue: reading the exemplars, every tile of the training shapes of {root} ...",
          file=sys.stderr, flush=True)
    records = list(open_split(root, "train", resolution))
    if not records:
        raise DatasetError(f"the train split of {root} holds no shapes for the surface rescue; pass --rescue-data")
    return SurfaceRescue.from_latent_cache(completer, records, Path(root) / "cache", ratio)


def _hints(completer, data: Path):
    """The retrieval index of the train split of ``data`` for an SLT's retrieval hints."""
    from poclab.cli.common import data_root
    from poclab.data.dataset import open_split
    from poclab.pipelines.baselines import RetrievalIndex

    resolution = completer.config.resolution
    root = data_root(data, resolution)
    print(f"retrieval hints: reading the latents of the training shapes of {root} ...", file=sys.stderr, flush=True)
    records = list(open_split(root, "train", resolution))
    if not records:
        raise DatasetError(f"the train split of {root} holds no shapes for the retrieval hints; pass a --hint-data "
                           "with training shapes")
    return RetrievalIndex.from_latent_cache(completer, records, Path(root) / "cache")
