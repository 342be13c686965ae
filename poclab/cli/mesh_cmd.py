"""``poclab mesh SDF.npz -o OUT.obj``: marching cubes of a stored SDF grid.

Vertices are in cube coordinates [-1, 1]^3, or with ``--world`` mapped back to the original mesh's coordinates with
the normalization stored in the file (x_mesh = x_cube / scale + center).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from poclab.errors import SDFError
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.mesh_io import MESH_FORMATS, save_mesh
from poclab.geometry.sdf import load_sdf_npz


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "mesh",
        help="extract the surface of an SDF .npz with marching cubes",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("sdf", type=Path, help="SDF file written by `poclab sdf` (or any .npz with an 'sdf' grid)")
    parser.add_argument("-o", "--output", type=Path, required=True, help=f"output mesh ({', '.join(MESH_FORMATS)})")
    parser.add_argument("--level", type=float, default=0.0, help="iso-level, cube units (default 0: the surface)")
    parser.add_argument("--world", action="store_true", help="write vertices in the original mesh's coordinates")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    sdf, normalization = load_sdf_npz(args.sdf)
    if args.world and normalization is None:
        raise SDFError(f"{args.sdf}: stores no normalization (center, scale), so --world cannot apply; drop --world")
    try:
        mesh = sdf_to_mesh(sdf, level=args.level, normalization=normalization if args.world else None)
    except SDFError as exc:  # e.g. no zero crossing: say which file
        raise SDFError(f"{args.sdf}: {exc}") from None
    save_mesh(mesh, args.output)
    frame = "mesh" if args.world else "cube"
    print(
        f"{args.sdf.name}: {sdf.shape[0]}^3 grid, level {args.level:g} -> {len(mesh.vertices)} vertices, "
        f"{len(mesh.faces)} faces ({frame} coordinates, watertight: {mesh.is_watertight}) -> {args.output}"
    )
    return 0
