"""Procedural shape categories in the spirit of ShapeNet and ABC, built as exact boolean unions of solids.

Each category's generator draws every choice (structural variant and continuous proportions) from a numpy
``Generator``, so a seed fixes the shape. :func:`make_shape` returns a closed, watertight, outward-oriented triangle
mesh normalized into the cube [-1, 1]^3 (bounding box centred, longest side spanning [-0.95, 0.95]), up = +y.

The variant name of a mesh (e.g. ``"pedestal-slats-arms"`` for a chair) is in ``mesh.metadata["variant"]``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh
from manifold3d import Manifold

from poclab.data.shapes.airplane import make_airplane
from poclab.data.shapes.cabinet import make_cabinet
from poclab.data.shapes.chair import make_chair
from poclab.data.shapes.lamp import make_lamp
from poclab.data.shapes.mechanical import make_mechanical
from poclab.data.shapes.primitives import to_trimesh
from poclab.data.shapes.table import make_table
from poclab.data.shapes.vessels import make_mug, make_vase
from poclab.errors import DatasetError

# Bump when any generator changes the shape it returns for a seed: data sets record it and refuse to mix versions.
GENERATOR_VERSION = "1"

GENERATORS: dict[str, Callable[[np.random.Generator], tuple[Manifold, str]]] = {
    "chair": make_chair,
    "table": make_table,
    "lamp": make_lamp,
    "vase": make_vase,
    "mug": make_mug,
    "airplane": make_airplane,
    "cabinet": make_cabinet,
    "mechanical": make_mechanical,
}
CATEGORIES: tuple[str, ...] = tuple(GENERATORS)

# Keep clear of the cube's faces so marching cubes closes every surface.
PAD = 0.05


def check_categories(categories: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Validate category names (a sequence or a comma-separated string); raise DatasetError naming the valid ones."""
    names = tuple(c.strip() for c in categories.split(",")) if isinstance(categories, str) else tuple(categories)
    unknown = [c for c in names if c not in GENERATORS]
    if unknown or not names:
        raise DatasetError(f"unknown shape categories {unknown or names!r}; choose from {', '.join(CATEGORIES)}")
    if len(set(names)) != len(names):
        raise DatasetError(f"categories {names!r} repeat a name; list each category once")
    return names


def make_shape(category: str, seed: int | np.random.Generator | np.random.SeedSequence) -> trimesh.Trimesh:
    """A normalized mesh of ``category`` drawn with ``seed`` (an int, a SeedSequence or a Generator).

    Returns a watertight trimesh in cube coordinates with ``metadata = {"category": ..., "variant": ...}``.
    """
    (name,) = check_categories((category,))
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    solid, variant = GENERATORS[name](rng)
    mesh = to_trimesh(solid, pad=PAD)
    mesh.metadata.update(category=name, variant=variant)
    return mesh
