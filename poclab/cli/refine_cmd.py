"""``poclab refine SDF_OR_MESH [--steps N] -o OUT``: AutoDecoder refinement of a shape's P-VAE codes.

Every tile of the shape is encoded (the P-VAE's single pass), then its code is optimized with Adam through the
frozen decoder on the L1 error of the decoded tile, starting from the encoder mean plus N(0, noise^2) noise (paper
section 4.2; 200 steps per patch in appendix E.2). Prints the mean L1 error and the reconstruction metrics (IoU, F1,
CD, HD) of the encoder's and of the refined codes, and the time of each. OUT is the refined reconstruction: an SDF
``.npz`` (with the input's normalization, when it has one) or a mesh (.obj, .ply, .stl, .off, .glb) in cube
coordinates.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from poclab.cli.common import check_has_surface, finite_or_none, format_json, format_metric
from poclab.errors import SDFError
from poclab.geometry.sdf import SIGN_METHODS
from poclab.geometry.surface_sampling import DEFAULT_POINTS

RECON_METRICS = ("l1", "iou", "f1", "cd", "hd")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "refine",
        help="optimize a shape's tile codes through the frozen P-VAE decoder (AutoDecoder)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("input", type=Path, help="the shape: a mesh file or an SDF .npz at the model's resolution")
    parser.add_argument("-o", "--out", type=Path, required=True, help="refined SDF (.npz) or mesh (.obj, .ply, ...)")
    parser.add_argument("--steps", type=int, default=200, help="Adam steps (default 200, as in the paper)")
    parser.add_argument("--lr", type=float, default=5e-3, help="Adam learning rate (default 5e-3)")
    parser.add_argument("--noise", type=float, default=1e-2, help="std of the start's noise (default 1e-2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the start's noise and the surface samples")
    parser.add_argument("--vae", type=Path, help="P-VAE checkpoint (default: the shipped tiny model)")
    parser.add_argument("--sign", choices=SIGN_METHODS, default="winding",
                        help="SDF sign method for mesh inputs (default winding)")
    parser.add_argument(
        "--points", type=int, default=DEFAULT_POINTS, help=f"surface samples per mesh (default {DEFAULT_POINTS})"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Imported here so that `poclab --help` does not load torch.
    from poclab.geometry.mesh_io import check_mesh_path, save_mesh
    from poclab.geometry.metrics import MetricConfig
    from poclab.geometry.sdf import check_sdf_path, save_sdf_npz
    from poclab.models.checkpoint import default_checkpoint, load_checkpoint
    from poclab.models.grid_codes import decode_grid
    from poclab.complete.refine import RefineSettings, reconstruction_metrics, refine_codes
    from poclab.complete.shape_input import load_shape_grid, surface_mesh

    settings = RefineSettings(steps=args.steps, lr=args.lr, noise=args.noise, seed=args.seed)  # checks them first
    MetricConfig(points=args.points, seed=args.seed)  # and --points, before minutes of refinement
    if args.out.suffix.lower() == ".npz":
        check_sdf_path(args.out)  # before the work, not after it
    else:
        check_mesh_path(args.out)
    checkpoint = load_checkpoint(args.vae or default_checkpoint("pvae"), "pvae")
    pvae, resolution = checkpoint.model, checkpoint.config.resolution
    shape = load_shape_grid(args.input, resolution, sign=args.sign)
    check_has_surface(shape.sdf, args.input, args.sign, "a shape that has a surface")
    result = refine_codes(pvae, shape.sdf, settings.steps, settings.lr, settings.noise, settings.seed,
                          resolution=resolution, record_every=settings.steps, progress=not args.json)
    metrics = reconstruction_metrics(pvae, shape.sdf, result, resolution, points=args.points, seed=args.seed)

    refined = decode_grid(pvae, result.codes, resolution)
    if args.out.suffix.lower() == ".npz":
        save_sdf_npz(args.out, refined, shape.normalization)
    else:
        mesh = surface_mesh(refined)
        if len(mesh.faces) == 0:
            raise SDFError(f"the refined SDF of {args.input} has no zero crossing, so there is no mesh to write; "
                           "write the SDF instead (-o OUT.npz) or check that the P-VAE is trained")
        save_mesh(mesh, args.out)

    if args.json:
        report = {"input": str(args.input), "output": str(args.out), "preset": checkpoint.config.name,
                  "resolution": resolution, "steps": settings.steps, "lr": settings.lr, "noise": settings.noise,
                  "seed": settings.seed, "timings_ms": result.timings,
                  "errors": [float(e) for e in result.history.errors],
                  "metrics": {k: {m: finite_or_none(v) for m, v in row.items()} for k, row in metrics.items()}}
        print(format_json(report))
        return 0
    print(f"refined {args.input} ({checkpoint.config.n_tokens} tiles, {settings.steps} steps) -> {args.out}")
    print("codes    " + "  ".join(f"{m.upper():>8}" for m in RECON_METRICS) + "      time")
    encode, refine = result.timings["encode"], result.timings["refine"]
    for name, ms in (("encoder", encode), ("refined", encode + refine)):
        cells = "  ".join(f"{format_metric(metrics[name][m]):>8}" for m in RECON_METRICS)
        print(f"{name:<8} {cells}  {ms / 1000:7.3f} s")
    print(f"refinement: {result.timings['per_step']:.1f} ms per step on this machine "
          "(paper, on a GPU: about 0.04 s for the encoder, 25 s for 200 steps)")
    return 0
