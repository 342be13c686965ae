"""``poclab metrics PRED GT``: every completion metric of the paper for one shape, as a table or as JSON.

PRED, GT and ``--partial`` may each be a mesh file (any format :func:`poclab.geometry.mesh_io.load_mesh` reads) or an
SDF ``.npz`` (keys ``sdf``, ``resolution``, ``center``, ``scale``), which is turned into a mesh by marching cubes.

All shapes are compared in one frame, the ground truth's normalized cube:
- a GT mesh file is normalized into [-1, 1]^3 (:func:`poclab.geometry.mesh_io.normalize_mesh`), and mesh files given
  as PRED or ``--partial`` are moved with that same normalization, so they must be in the GT file's coordinates;
- a GT ``.npz`` already lives in its cube; its stored normalization (if any) moves mesh files into it, and without
  one, mesh files are taken to be in cube coordinates already;
- an ``.npz`` given as PRED or ``--partial`` is moved from its own normalization into the GT's when both are stored;
- ``--pred-in-cube`` takes a PRED mesh file as it is, already in the GT's cube: what ``poclab complete`` and
  ``poclab mesh`` write without ``--world``. Without the flag, such a file is detected when its own coordinates fit
  the GT's box in the cube far better than the same file moved by the GT's normalization, and a warning says so.

IoU needs two grids: it is reported when both inputs are ``.npz`` files, or when ``-r RES`` voxelizes mesh inputs
at RES^3 (in the GT's frame) to match.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import trimesh

from poclab.errors import PoclabError, SDFError
from poclab.geometry.grid import Normalization, check_resolution
from poclab.geometry.metrics import METRIC_NAMES, MetricConfig, compute_metrics
from poclab.geometry.surface_sampling import DEFAULT_POINTS

METRIC_MEANINGS = {
    "iou": "IoU of the inside sets (sdf < 0) of the two grids",
    "f1": "F-score at 1% of the cube side (0.02)",
    "precision": "predicted points within 0.02 of the ground truth",
    "recall": "ground-truth points within 0.02 of the prediction",
    "cd": "L2 Chamfer x 1000 (GT bounding-box diagonal = 1)",
    "hd": "symmetric Hausdorff (GT bounding-box diagonal = 1)",
    "uhd": "partial input -> completion Hausdorff (diagonal = 1)",
    "nc": "mean |n_pred . n_gt| of nearest ground-truth points",
    "in": "% of normals more than 5 degrees off (lower is better)",
    "cmp": "recall at 1.5% of the cube side (0.03)",
}
NOT_COMPUTED = {
    "iou": "needs two grids in one frame: SDF .npz inputs or -r RES",
    "uhd": "needs --partial",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "metrics",
        help="compare a completed shape with its ground truth (IoU, F1, CD, HD, UHD, NC, IN, CMP)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("pred", type=Path, help="the completed shape: a mesh file or an SDF .npz")
    parser.add_argument("gt", type=Path, help="the ground-truth shape: a mesh file or an SDF .npz")
    parser.add_argument("--partial", type=Path, help="the partial input (mesh or .npz), for UHD")
    parser.add_argument(
        "--points", type=int, default=DEFAULT_POINTS, help=f"surface samples per shape (default {DEFAULT_POINTS})"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the surface sampling (default 0)")
    parser.add_argument(
        "-r", "--resolution", type=int, help="voxelize mesh inputs at RES^3 so that IoU can be reported"
    )
    parser.add_argument(
        "--pred-in-cube", action="store_true",
        help="PRED is a mesh in the GT's cube already (written by `poclab complete`/`poclab mesh` without --world)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object (null: not computed, or infinite)"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = MetricConfig(points=args.points, seed=args.seed)
    resolution = None if args.resolution is None else check_resolution(args.resolution)

    if args.pred_in_cube and _is_sdf_file(args.pred):
        raise PoclabError(f"{args.pred}: --pred-in-cube is for mesh files; an SDF .npz carries its own frame, "
                          "drop --pred-in-cube")
    gt_mesh, gt_sdf, frame = _load_ground_truth(args.gt, resolution)
    pred_mesh, pred_sdf = _load_in_frame(args.pred, None if args.pred_in_cube else frame, resolution)
    partial_mesh = None if args.partial is None else _load_in_frame(args.partial, frame, None)[0]
    if partial_mesh is not None and len(partial_mesh.faces) == 0:
        print(f"warning: {args.partial} has no surface, so UHD (partial input -> completion) has no points to "
              "measure and is 0 by convention", file=sys.stderr)
    if (frame is not None and not args.pred_in_cube and not _is_sdf_file(args.pred)
            and _looks_like_cube_coordinates(pred_mesh, gt_mesh, frame)):
        print(f"warning: {args.pred} fits {args.gt}'s box in the cube [-1, 1]^3 as it is, and not once moved from "
              f"that file's coordinates: if `poclab complete` or `poclab mesh` wrote it without --world, pass "
              "--pred-in-cube (or write it with --world); these scores assume the GT file's coordinates",
              file=sys.stderr)
    if pred_sdf is None or gt_sdf is None:
        pred_sdf = gt_sdf = None  # IoU needs both grids
    metrics = compute_metrics(pred_mesh, gt_mesh, partial_mesh, pred_sdf=pred_sdf, gt_sdf=gt_sdf, config=config)

    if args.json:
        print(json.dumps({name: _json_value(metrics[name]) for name in METRIC_NAMES}))
    else:
        print(format_table(metrics))
    return 0


def format_table(metrics: dict[str, float | None]) -> str:
    """An aligned three-column table (metric, value, meaning) in the order of :data:`METRIC_NAMES`."""
    rows = []
    for name in METRIC_NAMES:
        value = metrics[name]
        if value is None:
            rows.append((name, "-", NOT_COMPUTED.get(name, "not computed")))
        else:
            rows.append((name, f"{value:.4f}", METRIC_MEANINGS[name]))
    width_name = max(len(r[0]) for r in rows)
    width_value = max(len(r[1]) for r in rows)
    return "\n".join(f"{n:<{width_name}}  {v:>{width_value}}  {m}" for n, v, m in rows)


def _json_value(value: float | None) -> float | None:
    # Strict JSON has no Infinity: an empty prediction's infinite distances print as null.
    return None if value is None or not math.isfinite(value) else value


def _is_sdf_file(path: Path) -> bool:
    return path.suffix.lower() == ".npz"


def _load_ground_truth(path: Path, resolution: int | None):
    """(mesh in its cube frame, grid or None, the frame's Normalization or None for 'already in cube units')."""
    from poclab.geometry.marching import sdf_to_mesh
    from poclab.geometry.mesh_io import load_mesh, normalize_mesh
    from poclab.geometry.sdf import load_sdf_npz, mesh_to_sdf

    if _is_sdf_file(path):
        sdf, normalization = load_sdf_npz(path)
        try:
            return sdf_to_mesh(sdf), sdf, normalization
        except SDFError as exc:  # e.g. a ground truth with no zero crossing: say which file
            raise SDFError(f"{path}: {exc}") from None
    mesh, normalization = normalize_mesh(load_mesh(path))
    return mesh, None if resolution is None else mesh_to_sdf(mesh, resolution), normalization


def _load_in_frame(path: Path, frame: Normalization | None, resolution: int | None):
    """(mesh moved into the ground truth's cube frame, grid or None) of a prediction or partial input."""
    from poclab.geometry.marching import sdf_to_mesh
    from poclab.geometry.mesh_io import load_mesh
    from poclab.geometry.sdf import load_sdf_npz, mesh_to_sdf

    if not _is_sdf_file(path):
        mesh = load_mesh(path)
        if frame is not None:
            mesh.vertices = frame.apply(mesh.vertices)
        return mesh, None if resolution is None else mesh_to_sdf(mesh, resolution)

    sdf, own = load_sdf_npz(path)
    # A completion without a zero crossing is a (bad) result, not bad input: score it as an empty surface.
    mesh = sdf_to_mesh(sdf) if sdf.min() < 0 < sdf.max() else trimesh.Trimesh()
    if own is None or frame is None or _same_frame(own, frame):
        return mesh, sdf
    mesh.vertices = frame.apply(own.invert(mesh.vertices))
    return mesh, None  # a grid in another frame would need resampling; no IoU rather than a wrong one


def _looks_like_cube_coordinates(pred: trimesh.Trimesh, gt: trimesh.Trimesh, frame: Normalization) -> bool:
    """Whether ``pred`` (moved into GT's cube by ``frame``) was in cube coordinates already: a mesh file of poclab's
    own output compared with a GT file in other coordinates. True when the file's own coordinates fit the GT's box
    in the cube (volume IoU of the two boxes) above one half, and better by more than 0.1 than once moved by
    ``frame`` (a shift of a tenth of the box already costs most of F1). A ``frame`` near the identity (a GT already
    normalized) makes both fits equal: then nothing is wrong and it is False. A GT inside the cube but not normalized
    (a sphere of radius 0.8, which normalization scales to 0.95) against a prediction near its box warns too:
    which frame the prediction is in cannot be told there, and the warning names the flag that settles it."""
    if len(pred.vertices) == 0 or len(gt.vertices) == 0:
        return False
    raw = frame.invert(np.asarray(pred.vertices))
    as_is = _box_iou((raw.min(axis=0), raw.max(axis=0)), gt.bounds)
    moved = _box_iou(pred.bounds, gt.bounds)
    return bool(as_is > 0.5 and as_is > moved + 0.1)


def _box_iou(a, b) -> float:
    """Volume IoU of two axis-aligned boxes, each (lower corner, upper corner)."""
    (lo_a, hi_a), (lo_b, hi_b) = (np.asarray(a[0]), np.asarray(a[1])), (np.asarray(b[0]), np.asarray(b[1]))
    inter = float(np.prod(np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0.0, None)))
    union = float(np.prod(hi_a - lo_a) + np.prod(hi_b - lo_b)) - inter
    return inter / union if union > 0 else 0.0


def _same_frame(a: Normalization, b: Normalization) -> bool:
    return bool(np.allclose(a.center, b.center, atol=1e-6) and math.isclose(a.scale, b.scale, rel_tol=1e-6))
