"""``poclab complete MESH_OR_SDF --task TASK -o OUT.obj``: complete a shape from part of its tiles.

The input (a mesh, normalized into the cube, or an SDF ``.npz`` at the model's resolution) is the whole shape; the
task's mask hides some of its tiles (known-empty tiles count as given) and the SLT completes them. Because the whole
shape is at hand, it is also the ground truth: the metrics of the completion are reported unless ``--no-metrics``.
The mesh is written in cube coordinates, or in the input mesh's coordinates with ``--world``.

``--samples K`` draws K completions from the flow sampler (``poclab.complete.sampling``) instead of the SLT's one
mean completion, and writes ``OUT/sample_00.obj``, ``OUT/sample_01.obj``, ... into the directory ``-o OUT``. The
same ``--seed`` gives the same files, byte for byte (it also seeds the random tasks' masks); ``--json`` adds each
sample's metrics and their diversity (TMD, the mean Chamfer distance between the samples, in CD units).
``--temperature`` scales the sampler's source noise, ``--flow-steps`` sets its Euler steps per sample and
``--oversample M`` how many candidates it draws per kept sample (K spread ones of M x K draws). ``--neighbours
DATA`` starts samples 1 to K-1 from the K-1 training shapes of the data set DATA nearest at the given tiles
(neighbour starts, ``poclab.complete.sampling``), at flow time ``--neighbour-time``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from poclab.cli.common import (
    add_sampling_arguments, check_has_surface, check_sampling_arguments, data_root, finite_or_none, format_json,
    format_metric, neighbour_index, sampling_settings,
)
from poclab.errors import PoclabError, SDFError
from poclab.geometry.metrics import MetricConfig, compute_metrics
from poclab.geometry.sdf import SIGN_METHODS
from poclab.geometry.surface_sampling import DEFAULT_POINTS

TASK_NAMES = ("half", "oct", "r25", "r50", "r75")  # poclab.models.masks.TASKS, lower-cased
KEEP_GIVEN = ("sdf", "latents", "predicted")  # poclab.complete.completer.KEEP_GIVEN (a test keeps them equal)
RUNTIMES = ("torch", "onnx", "onnx-int8")  # poclab.complete.onnx_runtime.RUNTIMES (the same test)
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
    parser.add_argument("-o", "--out", type=Path, required=True,
                        help="output mesh (.obj, .ply, .stl, .off, .glb); with --samples, a directory")
    parser.add_argument("--samples", type=int, metavar="K",
                        help="draw K completions from the flow sampler instead of the SLT's mean completion")
    parser.add_argument("--sampler", type=Path, help="flow sampler checkpoint (default: the shipped tiny model)")
    add_sampling_arguments(parser)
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
        help="what the completion keeps of the given tiles: the input's SDF (default), its latents, or the SLT's "
             "output",
    )
    parser.add_argument(
        "--runtime", choices=RUNTIMES, default="torch",
        help=RUNTIME_HELP,
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.samples is not None:
        return run_samples(args)
    check_sampling_arguments(args)
    # Imported here so that `poclab --help` does not load torch.
    from poclab.geometry.mesh_io import check_mesh_path, save_mesh
    from poclab.models.masks import task_mask
    from poclab.complete.completer import Completer
    from poclab.complete.shape_input import partial_mesh, surface_mesh

    check_mesh_path(args.out)  # before the work, not after it
    metric_config = None if args.no_metrics else MetricConfig(points=args.points, seed=args.seed)  # checks --points

    completer = Completer.from_checkpoints(args.vae, args.checkpoint, keep_given=args.keep_given,
                                           runtime=args.runtime)
    shape = load_input(args, completer.config.resolution)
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
    save_mesh(in_output_frame(mesh, shape, args.world), args.out)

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
    for note in result.warnings:
        print(f"warning: {note}")
    if metrics is not None:
        print("  ".join(f"{k.upper()} {format_metric(v)}" for k, v in metrics.items() if v is not None))
    return 0


def load_input(args: argparse.Namespace, resolution: int):
    """The input shape's grid (``load_shape_grid``), checked for ``--world`` and, unless ``--no-metrics``, for a
    surface to score against."""
    from poclab.complete.shape_input import load_shape_grid

    shape = load_shape_grid(args.input, resolution, sign=args.sign)
    if args.world and shape.normalization is None:
        raise SDFError(f"{args.input}: stores no normalization (center, scale), so --world cannot apply; drop --world")
    if not args.no_metrics:
        check_has_surface(shape.sdf, args.input, args.sign, "--no-metrics to complete it without scores")
    return shape


def in_output_frame(mesh, shape, world: bool):
    """``mesh`` in cube coordinates, or with ``world`` a copy in the input mesh's coordinates."""
    if not world:
        return mesh
    mesh = mesh.copy()
    mesh.vertices = shape.normalization.invert(mesh.vertices)
    return mesh


def sample_names(k: int) -> list[str]:
    """``sample_00.obj`` ... for K samples (more digits when K > 100, so that the names sort in sample order)."""
    digits = max(2, len(str(k - 1)))
    return [f"sample_{i:0{digits}d}.obj" for i in range(k)]


def run_samples(args: argparse.Namespace) -> int:
    """``complete --samples K``: K sampled completions into the directory ``-o``, with their metrics and TMD."""
    from poclab.complete.completer import Completer
    from poclab.complete.sampling import SampledCompleter, check_sample_count
    from poclab.complete.shape_input import partial_mesh, surface_mesh
    from poclab.geometry.diversity import mesh_tmd
    from poclab.geometry.mesh_io import save_mesh
    from poclab.models.masks import task_mask

    if args.samples < 1:
        raise PoclabError(f"--samples must be a positive integer, got {args.samples}; ask for --samples 1 or more")
    check_sampling_arguments(args)
    if args.keep_given != "sdf" or args.runtime != "torch":
        raise PoclabError("--keep-given and --runtime apply to the SLT's completion; drop them with --samples")
    if args.out.exists() and not args.out.is_dir():
        raise PoclabError(f"-o {args.out} is a file; with --samples, -o names a directory for sample_00.obj ...")
    if not args.out.parent.exists():
        raise PoclabError(f"-o {args.out}: directory {args.out.parent} does not exist; create it first")
    metric_config = None if args.no_metrics else MetricConfig(points=args.points, seed=args.seed)
    completer = Completer.from_checkpoints(args.vae, args.checkpoint)
    config = completer.config
    k = check_sample_count(args.samples, config.resolution)  # before the shape is read (a mesh takes seconds)
    neighbours = None if args.neighbours is None else neighbour_index(
        completer, data_root(args.neighbours, config.resolution))
    sampled = SampledCompleter.over(completer, args.sampler, sampling_settings(args), neighbours)
    shape = load_input(args, config.resolution)
    mask = task_mask(args.task, config.tiles_per_axis, args.seed)
    result = sampled.sample(shape.sdf, mask, k, seed=args.seed)

    empty = [i for i, sample in enumerate(result.samples) if len(sample.mesh.faces) == 0]
    if empty:
        raise SDFError(f"samples {empty} of {args.input} have no surface (no zero crossing), so there is no mesh to "
                       "write; check that the checkpoints are trained")
    args.out.mkdir(exist_ok=True)
    metrics, diversity = [], None
    if not args.no_metrics:
        gt_mesh = surface_mesh(shape.sdf)
        partial = partial_mesh(gt_mesh, mask, config.tiles_per_axis)
        metrics = [compute_metrics(s.mesh, gt_mesh, partial, s.sdf, shape.sdf, metric_config) for s in result.samples]
        diversity = mesh_tmd([s.mesh for s in result.samples], gt_mesh, args.points, args.seed)
    outputs = []
    for name, sample in zip(sample_names(k), result.samples):
        outputs.append(str(save_mesh(in_output_frame(sample.mesh, shape, args.world), args.out / name)))

    report = {
        "input": str(args.input),
        "output": str(args.out),
        "task": args.task,
        "seed": args.seed,
        "preset": config.name,
        "resolution": config.resolution,
        "tiles": config.n_tokens,
        "given_tiles": list(result.samples[0].given),
        **sampled.report(),
        "timings_ms": result.timings,
        "warnings": list(result.samples[0].warnings),
        "diversity": finite_or_none(diversity),
        "samples": [{"output": out, "seed": seed, "start": start, "faces": int(len(s.mesh.faces)),
                     "metrics": None if not metrics else {m: finite_or_none(v) for m, v in metrics[i].items()}}
                    for i, (out, seed, start, s) in enumerate(zip(outputs, result.seeds, result.starts,
                                                                  result.samples))],
    }
    if args.json:
        print(format_json(report))
        return 0
    from_neighbours = sum(start is not None for start in result.starts)
    started = f", {from_neighbours} started from neighbours" if from_neighbours else ""
    settings = sampled.settings
    if settings.first_from_mean:
        started += (f", sample 0 from the SLT's mean at t {settings.mean_time:g} ({settings.first_steps} steps, "
                    f"temperature {settings.first_temperature:g})")
    print(f"sampled {k} completions of {args.input} ({args.task}: {len(result.samples[0].given)} of "
          f"{config.n_tokens} tiles given; temperature {settings.temperature:g}, {settings.steps} flow steps, "
          f"{sampled.candidate_count(k)} drawn{started}) -> "
          f"{args.out}/, {result.timings['total']:.0f} ms")
    for note in result.samples[0].warnings:
        print(f"warning: {note}")
    for i, scores in enumerate(metrics):
        print(f"  {sample_names(k)[i]}: " + "  ".join(f"{m.upper()} {format_metric(v)}" for m, v in scores.items()
                                                      if v is not None))
    if diversity is not None:
        print(f"diversity (TMD) {format_metric(diversity)}")
    return 0
