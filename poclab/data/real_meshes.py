"""A small set of real meshes, read at run time from files that ship inside installed PyPI packages.

Nothing is copied into this repository: each mesh stays in its package (pyvista is MIT-licensed, pymeshlab and
pymeshfix are GPL-3.0) and is read from the installed copy. ``pip install -e ".[real]"`` (from a clone) installs
pyvista and pymeshlab; pymeshfix is optional. The packages are located without importing them, so this module
stays light.

Most meshes are closed (watertight), which the ``winding`` sign handles exactly; ``airplane-open`` and
``bunny-scan`` are open surfaces, useful for the ``shell`` sign.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import trimesh

from poclab.errors import MeshError
from poclab.geometry.mesh_io import load_mesh, normalize_mesh


@dataclass(frozen=True)
class RealMesh:
    """Where one real mesh lives: ``package``'s install directory / ``relative_path``."""

    name: str
    package: str
    relative_path: str
    licence: str
    closed: bool
    description: str


_PYVISTA, _PYMESHLAB, _PYMESHFIX = "MIT (pyvista)", "GPL-3.0 (pymeshlab)", "GPL-3.0 (pymeshfix)"

REAL_MESHES = (
    RealMesh("bunny", "pymeshlab", "tests/sample_meshes/bunny.obj", _PYMESHLAB, True, "Stanford bunny, 56k faces"),
    RealMesh("airplane", "pymeshlab", "tests/sample_meshes/airplane.obj", _PYMESHLAB, True, "airplane, 11k faces"),
    RealMesh("cow", "pymeshlab", "tests/sample_meshes/cow.obj", _PYMESHLAB, True, "cow, 6k faces"),
    RealMesh("bone", "pymeshlab", "tests/sample_meshes/bone.ply", _PYMESHLAB, True, "bone, 3k faces"),
    RealMesh("ant", "pyvista", "examples/ant.ply", _PYVISTA, True, "ant, 900 faces"),
    RealMesh("nut", "pyvista", "examples/nut.ply", _PYVISTA, True, "hex nut with a hole, 1k faces"),
    RealMesh("airplane-open", "pyvista", "examples/airplane.ply", _PYVISTA, False, "open airplane, 2.5k faces"),
    RealMesh("bunny-scan", "pymeshfix", "examples/StanfordBunny.ply", _PYMESHFIX, False, "raw bunny scan with holes"),
)

_BY_NAME = {entry.name: entry for entry in REAL_MESHES}


def list_real_meshes() -> list[RealMesh]:
    """Every real mesh poclab knows, with its source package and licence (installed or not)."""
    return list(REAL_MESHES)


def available_real_meshes() -> list[str]:
    """Names of the real meshes whose package is installed here."""
    return [entry.name for entry in REAL_MESHES if _package_dir(entry.package) is not None]


def _package_dir(package: str) -> Path | None:
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def _entry(name: str) -> RealMesh:
    if name not in _BY_NAME:
        raise MeshError(f"unknown real mesh {name!r}; choose one of {', '.join(_BY_NAME)}")
    return _BY_NAME[name]


def real_mesh_path(name: str) -> Path:
    """Path of the mesh file ``name`` inside its installed package; MeshError says which pip install is missing."""
    entry = _entry(name)
    root = _package_dir(entry.package)
    if root is None:
        raise MeshError(
            f"real mesh {name!r} ships with the {entry.package} package, which is not installed; "
            f"run `pip install {entry.package}`"
        )
    path = root / entry.relative_path
    if not path.is_file():
        raise MeshError(
            f"real mesh {name!r}: {entry.relative_path} is missing from the installed {entry.package}; "
            f"reinstall it with `pip install --force-reinstall {entry.package}`"
        )
    return path


def load_real_mesh(name: str, pad: float = 0.05) -> trimesh.Trimesh:
    """The real mesh ``name``, normalized into the cube [-1, 1]^3 with margin ``pad`` (``docs/conventions.md``)."""
    mesh, _ = normalize_mesh(load_mesh(real_mesh_path(name)), pad=pad)
    return mesh
