"""A few shapes of one split of the embedded data set, built in memory in seconds.

The embedded data set (:mod:`poclab.data.dataset`, 640 shapes) takes minutes to build, and the first shapes of a
split are spread over it: the splits are dealt per category in shuffled blocks, so the first test chair may be the
first shape of the set while the first test vase is its 131st. :func:`split_subset` finds the first ``per_category``
shapes of a split in every category from the same rules (shape ``i``'s category, seed and split depend on ``i``
alone) and builds only those. Each record is identical, id and arrays alike, to the one a full build with the same
seed and resolution stores, so a table computed on the subset is a table on the first shapes of the real split.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from tqdm.auto import tqdm

from poclab.data.dataset import SIGN_METHOD, SPLITS, ShapeRecord, shape_id, shape_seed, shape_split
from poclab.data.shapes import CATEGORIES, check_categories, make_shape
from poclab.errors import DatasetError
from poclab.geometry.grid import check_resolution
from poclab.geometry.sdf import mesh_to_sdf

EMBEDDED_SPLITS = (0.8, 0.1, 0.1)  # the train/val/test fractions of the embedded data set
# Every category holds shapes of every split within its first few blocks of 20; searching this many ranks per
# category is far more than any small subset needs.
MAX_RANK = 10_000


def split_indices(
    split: str, per_category: int, seed: int = 0, categories: Sequence[str] | None = None
) -> list[int]:
    """Data set indices of the first ``per_category`` shapes of ``split`` in each category, in data set order.

    ``categories`` picks some of the embedded set's categories (default: all); the indices are those of the full
    embedded set (categories dealt round-robin over :data:`poclab.data.shapes.CATEGORIES`).
    """
    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")
    if not isinstance(per_category, (int, np.integer)) or per_category <= 0:
        raise DatasetError(f"per_category must be a positive integer, got {per_category!r}")
    wanted = CATEGORIES if categories is None else check_categories(categories)
    indices = []
    for position, category in enumerate(CATEGORIES):
        if category not in wanted:
            continue
        ranks = (r for r in range(MAX_RANK) if shape_split(seed, category, r, EMBEDDED_SPLITS) == split)
        for _, rank in zip(range(per_category), ranks):
            indices.append(rank * len(CATEGORIES) + position)
    return sorted(indices)


def split_subset(
    split: str = "test",
    per_category: int = 1,
    resolution: int = 64,
    seed: int = 0,
    categories: Sequence[str] | None = None,
    progress: bool = True,
) -> list[ShapeRecord]:
    """The first ``per_category`` shapes of ``split`` in each category, as records of an ``resolution``^3 build.

    Returns records in data set order, each with ``sdf`` (N, N, N) float32 (negative inside, cube units) and its mesh
    in cube coordinates, equal to what ``build_dataset(dir, count, resolution, seed)`` writes for the same shape.
    Cost: one SDF per shape, nothing else (timings in ``docs/performance.md``).
    """
    resolution = check_resolution(resolution)
    records = []
    for index in tqdm(split_indices(split, per_category, seed, categories), desc=f"{split} shapes", unit="shape",
                      disable=not progress):
        category = CATEGORIES[index % len(CATEGORIES)]
        mesh = make_shape(category, shape_seed(seed, index))
        sdf = mesh_to_sdf(mesh, resolution, sign=SIGN_METHOD).astype(np.float32)
        records.append(ShapeRecord(
            id=shape_id(index, category), category=category, split=split, sdf=sdf,
            vertices=np.asarray(mesh.vertices, np.float32), faces=np.asarray(mesh.faces, np.int32),
        ))
    return records
