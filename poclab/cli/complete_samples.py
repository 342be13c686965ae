"""``poclab complete INPUT --task T --samples K -o DIR``: K sampled completions (the ``--samples`` path of
:mod:`poclab.cli.complete_cmd`)."""

from __future__ import annotations

import argparse

from poclab.cli.common import check_has_surface, finite_or_none, format_json, format_metric
from poclab.errors import PoclabError, SDFError
from poclab.geometry.metrics import MetricConfig, compute_metrics


def sample_names(k: int) -> list[str]:
    """``sample_00.obj`` ... for K samples (more digits when K > 100, so that the names sort in sample order)."""
    digits = max(2, len(str(k - 1)))
    return [f"sample_{i:0{digits}d}.obj" for i in range(k)]


def run_samples(args: argparse.Namespace) -> int:
    from poclab.complete.sampling import SampledCompleter, check_sample_count
    from poclab.complete.shape_input import load_shape_grid, partial_mesh, surface_mesh
    from poclab.geometry.diversity import mesh_tmd
    from poclab.geometry.mesh_io import save_mesh
    from poclab.models.masks import task_mask

    if args.samples < 1:
        raise PoclabError(f"--samples must be a positive integer, got {args.samples}; ask for --samples 1 or more")
    if args.keep_given != "sdf" or args.runtime != "torch":
        raise PoclabError("--keep-given and --runtime apply to the SLT's completion; drop them with --samples")
    if args.out.exists() and not args.out.is_dir():
        raise PoclabError(f"-o {args.out} is a file; with --samples, -o names a directory for sample_00.obj ...")
    if not args.out.parent.exists():
        raise PoclabError(f"-o {args.out}: directory {args.out.parent} does not exist; create it first")
    metric_config = None if args.no_metrics else MetricConfig(points=args.points, seed=args.seed)
    sampled = SampledCompleter.from_checkpoints(args.vae, args.sampler, args.checkpoint)
    config = sampled.config
    k = check_sample_count(args.samples, config.resolution)  # before the shape is read (a mesh takes seconds)
    shape = load_shape_grid(args.input, config.resolution, sign=args.sign)
    if args.world and shape.normalization is None:
        raise SDFError(f"{args.input}: stores no normalization (center, scale), so --world cannot apply; drop --world")
    if not args.no_metrics:
        check_has_surface(shape.sdf, args.input, args.sign, "--no-metrics to complete it without scores")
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
        mesh = sample.mesh
        if args.world:
            mesh = mesh.copy()
            mesh.vertices = shape.normalization.invert(mesh.vertices)
        outputs.append(str(save_mesh(mesh, args.out / name)))

    report = {
        "input": str(args.input),
        "output": str(args.out),
        "task": args.task,
        "seed": args.seed,
        "preset": config.name,
        "resolution": config.resolution,
        "tiles": config.n_tokens,
        "given_tiles": list(result.samples[0].given),
        "timings_ms": result.timings,
        "warnings": list(result.samples[0].warnings),
        "diversity": finite_or_none(diversity),
        "samples": [{"output": out, "seed": seed, "faces": int(len(s.mesh.faces)),
                     "metrics": None if not metrics else {m: finite_or_none(v) for m, v in metrics[i].items()}}
                    for i, (out, seed, s) in enumerate(zip(outputs, result.seeds, result.samples))],
    }
    if args.json:
        print(format_json(report))
        return 0
    print(f"sampled {k} completions of {args.input} ({args.task}: {len(result.samples[0].given)} of "
          f"{config.n_tokens} tiles given) -> {args.out}/, {result.timings['total']:.0f} ms")
    for note in result.samples[0].warnings:
        print(f"warning: {note}")
    for i, scores in enumerate(metrics):
        print(f"  {sample_names(k)[i]}: " + "  ".join(f"{m.upper()} {format_metric(v)}" for m, v in scores.items()
                                                      if v is not None))
    if diversity is not None:
        print(f"diversity (TMD) {format_metric(diversity)}")
    return 0
