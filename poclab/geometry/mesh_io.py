"""Reading, checking, normalizing and writing triangle meshes.

:func:`load_mesh` reads OBJ, PLY, STL, OFF and GLB files into one :class:`trimesh.Trimesh` (a GLB scene is merged
with each node's transform applied) and rejects everything poclab cannot compute an SDF of: a missing file, an
unknown extension, a file that holds no mesh, no faces (a point cloud), NaN or infinite vertices, zero extent.
Every such problem raises :class:`poclab.errors.MeshError` with a one-line message naming the problem and the fix.

:func:`normalize_mesh` maps a mesh into the cube [-1, 1]^3 as ``docs/conventions.md`` says (bounding-box centre to
the origin, longest side to [-1 + pad, 1 - pad]); :func:`save_mesh` writes any of the formats atomically.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import trimesh

from poclab.atomic import atomic_write
from poclab.errors import MeshError
from poclab.geometry.grid import Normalization

MESH_FORMATS = (".obj", ".ply", ".stl", ".off", ".glb")

_FIX_FORMAT = f"use one of {', '.join(MESH_FORMATS)}"


def _check_extension(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_FORMATS:
        raise MeshError(f"{path}: unknown mesh extension {suffix or '(none)'!r}; {_FIX_FORMAT}")
    return suffix


def _as_single_mesh(loaded: object, path: Path) -> trimesh.Trimesh:
    """Merge a loaded scene into one mesh in world coordinates; reject geometry that has no triangles."""
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise MeshError(f"{path}: the file holds no geometry; export the object as a triangle mesh")
        # to_mesh() applies every node's transform, so instanced parts land where the scene shows them.
        triangle_parts = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not triangle_parts:
            raise MeshError(f"{path}: the scene holds no triangles (points or lines only); export a triangle mesh")
        loaded = loaded.to_mesh()
    if isinstance(loaded, trimesh.PointCloud):
        raise MeshError(f"{path}: the file is a point cloud with no faces; reconstruct a surface first (e.g. Poisson)")
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{path}: the file holds {type(loaded).__name__}, not triangles; export a triangle mesh")
    return loaded


# trimesh merges vertices by rounding coordinates times 1e8 to 64-bit integers, which overflow beyond about 9e10
MAX_COORDINATE = 1e10


def validate_mesh(mesh: trimesh.Trimesh, name: str = "mesh") -> trimesh.Trimesh:
    """Return ``mesh`` unchanged, or raise MeshError if it is empty, has no faces, non-finite vertices, coordinates
    beyond :data:`MAX_COORDINATE` or no extent.

    ``name`` (e.g. the file path) starts the error message so the user knows which input is at fault.
    """
    vertices = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.faces)
    if len(vertices) == 0:
        raise MeshError(f"{name}: the mesh is empty (no vertices); check that the file was exported with geometry")
    if len(faces) == 0:
        raise MeshError(f"{name}: the mesh has no faces (a point cloud); give a triangle mesh")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise MeshError(f"{name}: {bad} vertices are NaN or infinite; repair or remove them before use")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{name}: faces refer to vertices that do not exist; re-export the mesh")
    used = vertices[np.unique(faces)]
    largest = float(np.abs(used).max())
    if largest > MAX_COORDINATE:
        raise MeshError(f"{name}: coordinates reach {largest:.3g}, beyond {MAX_COORDINATE:.0e}, where merging vertices "
                        "overflows; rescale the mesh (e.g. to metres) and export it again")
    if float(np.ptp(used, axis=0).max()) <= 0.0:
        raise MeshError(f"{name}: the mesh has zero extent (all vertices coincide); give a non-degenerate mesh")
    return mesh


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read a triangle mesh from an OBJ, PLY, STL, OFF or GLB file, in the file's own units and axes.

    Duplicate vertices are merged (so an STL, which stores each triangle separately, comes out connected) and
    unreferenced vertices are dropped. Raises MeshError on any of the problems listed in the module docstring.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path}: no such file; check the path")
    if path.is_dir():
        raise MeshError(f"{path}: is a directory, not a mesh file; give a file ending in {', '.join(MESH_FORMATS)}")
    suffix = _check_extension(path)
    try:
        # process=False: validate the raw arrays first; trimesh's processing would silently drop NaN rows.
        loaded = trimesh.load(path, file_type=suffix[1:], process=False)
    except Exception as exc:  # trimesh raises many types on garbage input; all mean "not a readable mesh"
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise MeshError(f"{path}: not a readable {suffix[1:].upper()} mesh ({reason}); check the file") from None
    raw = validate_mesh(_as_single_mesh(loaded, path), str(path))
    mesh = trimesh.Trimesh(vertices=np.asarray(raw.vertices, dtype=np.float64), faces=raw.faces, process=True)
    return validate_mesh(mesh, str(path))


def normalize_mesh(mesh: trimesh.Trimesh, pad: float = 0.05) -> tuple[trimesh.Trimesh, Normalization]:
    """Map ``mesh`` into the cube: returns (a new mesh in cube coordinates, the Normalization that did it).

    x_cube = (x_mesh - center) * scale, with the bounding-box centre at the origin and the longest side spanning
    [-1 + pad, 1 - pad] (``docs/conventions.md``). ``pad`` in cube units, in [0, 1).
    """
    if not 0.0 <= pad < 1.0:
        raise MeshError(f"pad {pad!r} is outside [0, 1); use a small margin such as 0.05")
    validate_mesh(mesh)
    normalization = Normalization.fit(np.asarray(mesh.vertices), pad=pad)
    normalized = trimesh.Trimesh(
        vertices=normalization.apply(mesh.vertices), faces=np.array(mesh.faces), process=False
    )
    return normalized, normalization


def check_mesh_path(path: str | os.PathLike) -> str:
    """Check, before any work, that a mesh can be written to ``path``; returns its lower-case extension.

    Raises:
        MeshError: the extension names no mesh format, ``path`` is a directory, or its directory does not exist.
    """
    path = Path(path)
    if path.is_dir():  # first: a folder has no extension, and "unknown extension" would mislead
        raise MeshError(f"{path} is a directory; give a file name such as {path / 'completed.obj'}")
    suffix = _check_extension(path)
    if not path.parent.exists():
        raise MeshError(f"{path}: directory {path.parent} does not exist; create it first")
    return suffix


# Text formats write a fixed number of decimals (trimesh's defaults: OBJ 8, OFF 10); at least this many significant
# digits of the mesh's size are kept.
TEXT_DECIMALS = {".obj": 8, ".off": 10}
SIGNIFICANT_DIGITS = 8


def text_digits(mesh: trimesh.Trimesh, suffix: str) -> int:
    """Decimals for the vertices of an OBJ or OFF file: the format's default (:data:`TEXT_DECIMALS`) for meshes of
    size 1 or more, and more for smaller ones, so that a mesh in its own small units (1e-6 across) keeps
    :data:`SIGNIFICANT_DIGITS` of its size."""
    default = TEXT_DECIMALS[suffix]
    size = float(np.max(mesh.extents)) if len(mesh.vertices) else 1.0
    if not np.isfinite(size) or size <= 0:
        return default
    return max(default, SIGNIFICANT_DIGITS - math.floor(math.log10(size)))


def save_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike) -> Path:
    """Write ``mesh`` to ``path`` in the format its extension names (OBJ, PLY, STL, OFF, GLB); returns the path.

    The file is written to a temporary name in the same directory and renamed into place, so a reader never sees a
    half-written file and an interrupted write leaves any previous file intact.
    """
    path = Path(path)
    suffix = check_mesh_path(path)
    validate_mesh(mesh, str(path))
    options = {"digits": text_digits(mesh, suffix)} if suffix in TEXT_DECIMALS else {}
    data = mesh.export(file_type=suffix[1:], **options)
    payload = data.encode() if isinstance(data, str) else data
    return atomic_write(path, lambda handle: handle.write(payload))
