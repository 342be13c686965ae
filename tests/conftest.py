"""Shared fixtures: small closed meshes in cube coordinates and a factory of mesh files on disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

SPHERE_RADIUS = 0.6
BOX_EXTENTS = (1.2, 0.8, 1.0)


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
