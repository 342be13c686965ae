"""``poclab sdf MESH -o OUT.npz``: a mesh's signed distance field on the N^3 cell-centred grid.

The mesh is normalized into the cube [-1, 1]^3 (bounding-box centre to the origin, longest side to [-1 + pad,
1 - pad]) and sampled at the cell centres, negative inside. The .npz file holds ``sdf`` (N^3 float32),
``resolution``, ``center`` (3,) and ``scale`` with x_cube = (x_mesh - center) * scale, and ``sign``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from poclab.errors import SDFError
from poclab.geometry.grid import check_resolution
from poclab.geometry.mesh_io import load_mesh, normalize_mesh
from poclab.geometry.sdf import SIGN_METHODS, check_sdf_path, mesh_to_sdf, save_sdf_npz


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sdf",
        help="compute a mesh's signed distance field and save it as .npz",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("mesh", type=Path, help="input mesh (.obj, .ply, .stl, .off, .glb)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="output file, .npz")
    parser.add_argument("-r", "--resolution", type=int, default=64, help="grid size N (default 64)")
    parser.add_argument(
        "--sign", choices=SIGN_METHODS, default="winding",
        help="winding (default): exact distance, winding-number sign (closed meshes); shell: the paper's flood fill "
             "(open meshes)",
    )
    parser.add_argument(
        "--tile-size", type=int, default=16, help="tile size p; the resolution must be a multiple of it (default 16)"
    )
    parser.add_argument("--pad", type=float, default=0.05, help="margin inside the cube, cube units (default 0.05)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.tile_size <= 0:
        raise SDFError(f"--tile-size must be a positive integer that divides the resolution, got {args.tile_size}")
    resolution = check_resolution(args.resolution, args.tile_size)
    check_sdf_path(args.output)  # before the work, not after it
    start = time.perf_counter()
    mesh, normalization = normalize_mesh(load_mesh(args.mesh), pad=args.pad)
    sdf = mesh_to_sdf(mesh, resolution, sign=args.sign, progress=True)
    seconds = time.perf_counter() - start
    save_sdf_npz(args.output, sdf, normalization, sign=args.sign)
    print(
        f"{args.mesh.name}: {len(mesh.faces)} faces -> {resolution}^3 SDF ({args.sign} sign), "
        f"{(sdf < 0).mean():.1%} inside, in {seconds:.2f} s -> {args.output}"
    )
    if not (sdf < 0).any() and args.sign == "winding":
        # faces that all point inward are no cause (the winding sign takes |w| > 1/2); open, flat or thin ones are
        print("warning: no sample is inside: the winding number finds no inside in an open or flat mesh, or one "
              "thinner than a voxel; try --sign shell", file=sys.stderr)
    return 0
