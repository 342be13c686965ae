"""Shared fixtures and helpers: small closed meshes in cube coordinates, analytic sphere SDFs, a factory of mesh
files on disk, a small model configuration, and synthetic data sets built once per test session.

Plain helpers (not fixtures) are imported by name: ``from conftest import small_config, sphere_sdf_grid``.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
import trimesh

if TYPE_CHECKING:  # poclab is imported where it is used, so that collecting a test file stays light
    from poclab.models.config import ModelConfig

SPHERE_RADIUS = 0.6
BOX_EXTENTS = (1.2, 0.8, 1.0)
DEFAULT_SPLITS = (0.8, 0.1, 0.1)  # build_dataset's default train/val/test fractions


@pytest.fixture
def sphere_mesh() -> trimesh.Trimesh:
    """Closed icosphere of radius 0.6 at the origin (1280 faces, inscribed in the true sphere)."""
    return trimesh.creation.icosphere(subdivisions=3, radius=SPHERE_RADIUS)


@pytest.fixture
def box_mesh() -> trimesh.Trimesh:
    """Closed axis-aligned box with extents BOX_EXTENTS centred at the origin (12 faces)."""
    return trimesh.creation.box(extents=BOX_EXTENTS)


@pytest.fixture
def torus_mesh() -> trimesh.Trimesh:
    """Closed torus (genus one) around the y axis: major radius 0.55, minor radius 0.25."""
    return trimesh.creation.torus(major_radius=0.55, minor_radius=0.25, major_sections=48, minor_sections=24)


@pytest.fixture
def hollow_sphere_mesh() -> trimesh.Trimesh:
    """Closed sphere of radius 0.8 with an inward-facing inner sphere of radius 0.4: a solid shell with a cavity."""
    outer = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    inner.invert()
    return trimesh.util.concatenate([outer, inner])


@pytest.fixture
def write_mesh(tmp_path: Path):
    """Factory: write_mesh(mesh, "name.ext") exports a mesh to tmp_path and returns the path."""

    def write(mesh: trimesh.Trimesh, name: str) -> Path:
        path = tmp_path / name
        mesh.export(path)
        return path

    return write


def box_sdf(points: np.ndarray, extents=BOX_EXTENTS) -> np.ndarray:
    """Analytic signed distance of the centred axis-aligned box with the given extents (negative inside)."""
    q = np.abs(points) - np.asarray(extents) / 2.0
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def sphere_at(radius: float, center=(0.0, 0.0, 0.0), subdivisions: int = 5) -> trimesh.Trimesh:
    """Closed icosphere of ``radius`` centred at ``center`` (subdivision 5: 20480 faces, within ~1e-3 of the sphere)."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(center)
    return mesh


def sphere_sdf_grid(resolution: int, radius: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(N, N, N) float64 exact SDF of a sphere at the cell centres of the N^3 grid ([x, y, z] 'ij' order)."""
    from poclab.geometry.grid import grid_points

    d = np.linalg.norm(grid_points(resolution) - np.asarray(center), axis=1) - radius
    return d.reshape(resolution, resolution, resolution)


def small_config(name: str = "small", resolution: int = 32) -> ModelConfig:
    """A P-VAE on 8^3 tiles and a 1-layer SLT: every code path of the presets at a fraction of the cost."""
    from poclab.models.config import ModelConfig, PVAEConfig, SLTConfig

    vae = PVAEConfig(tile_size=8, encoder_channels=(4, 8, 8), latent_channels=4, decoder_channels=(8, 4),
                     blocks_per_stage=1, clamp=0.5)
    slt = SLTConfig(token_dim=vae.token_dim, tiles_per_axis=resolution // 8, width=32, heads=2, ff_dim=32, layers=1,
                    dropout=0.0)
    return ModelConfig(name=name, resolution=resolution, tile_size=8, vae=vae, slt=slt)


@dataclass(frozen=True)
class MeshRecord:
    """A training shape with its mesh, as the trainers read one: id, SDF grid, vertices and faces."""

    id: str
    sdf: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray


@pytest.fixture(scope="session")
def sphere_and_box_records() -> list[MeshRecord]:
    """Two training shapes at 32^3, built once: an icosphere of radius 0.6 and a 1.2 x 0.6 x 0.9 box."""
    from poclab.geometry.sdf import mesh_to_sdf

    meshes = [trimesh.creation.icosphere(2, radius=0.6), trimesh.creation.box((1.2, 0.6, 0.9))]
    return [MeshRecord(f"shape{i}", mesh_to_sdf(m, 32), np.asarray(m.vertices), np.asarray(m.faces))
            for i, m in enumerate(meshes)]


@pytest.fixture(scope="session")
def built_dataset(tmp_path_factory):
    """Factory: built_dataset(count, resolution, categories=None, splits=DEFAULT_SPLITS, seed=0) -> the root of that
    synthetic data set, built the first time a test asks for it in this test run. Read it, never write into it:
    a test that adds caches or files takes a copy with :func:`synthetic_dataset`."""
    built: dict[tuple, Path] = {}

    def get(count: int, resolution: int, categories: Sequence[str] | None = None,
            splits: Sequence[float] = DEFAULT_SPLITS, seed: int = 0) -> Path:
        from poclab.data.dataset import build_dataset
        from poclab.data.shapes import CATEGORIES

        categories = tuple(CATEGORIES if categories is None else categories)
        key = (count, resolution, categories, tuple(splits), seed)
        if key not in built:
            out = tmp_path_factory.mktemp("dataset") / "ds"
            built[key] = build_dataset(out, count, resolution=resolution, seed=seed, categories=categories,
                                       splits=splits, progress=False)
        return built[key]

    return get


@pytest.fixture
def synthetic_dataset(built_dataset, tmp_path: Path):
    """Factory: synthetic_dataset(count, resolution, ..., name="ds") -> tmp_path / name, this test's own copy of
    the data set :func:`built_dataset` builds once per session (same arguments)."""

    def copy(count: int, resolution: int, categories: Sequence[str] | None = None,
             splits: Sequence[float] = DEFAULT_SPLITS, seed: int = 0, name: str = "ds") -> Path:
        return Path(shutil.copytree(built_dataset(count, resolution, categories, splits, seed), tmp_path / name))

    return copy


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now, for the rendezvous of a two-process gloo test."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def join_or_fail(context, what: str, seconds: int = 120) -> None:
    """Wait for the processes of ``torch.multiprocessing.start_processes(..., join=False)``; kill them and fail the
    test after ``seconds`` instead of hanging."""
    import pytest

    for _ in range(seconds):
        if context.join(timeout=1):
            return
    for process in context.processes:
        process.kill()
    pytest.fail(f"{what} did not finish in time")
