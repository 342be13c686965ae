"""split_subset builds exactly the records a full data set build stores, and only those of the asked split."""

from __future__ import annotations

import numpy as np
import pytest

from poclab.data.dataset import ShapeDataset, shape_split
from poclab.data.shapes import CATEGORIES
from poclab.data.subset import EMBEDDED_SPLITS, split_indices, split_subset
from poclab.errors import DatasetError


def slow_split_indices(split: str, per_category: int, count: int) -> list[int]:
    """The obvious reference: walk the data set in order, counting each category's shapes of ``split``."""
    taken = {c: 0 for c in CATEGORIES}
    out = []
    for index in range(count):
        category = CATEGORIES[index % len(CATEGORIES)]
        if shape_split(0, category, index // len(CATEGORIES), EMBEDDED_SPLITS) == split and taken[category] < per_category:
            taken[category] += 1
            out.append(index)
    return out


@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_indices_match_a_walk_over_the_data_set(split):
    assert split_indices(split, 2) == slow_split_indices(split, 2, count=2000)


def test_records_equal_those_of_a_full_build(built_dataset):
    root = built_dataset(16, 32)
    built = {r.id: r for r in ShapeDataset(root, "test")}
    subset = split_subset("test", 1, resolution=32, categories=("chair", "mechanical"), progress=False)
    assert [r.id for r in subset] == ["000000-chair", "000015-mechanical"]
    assert set(built) >= {r.id for r in subset}
    for record in subset:
        stored = built[record.id]
        assert (record.category, record.split) == (stored.category, "test")
        for name in ("sdf", "vertices", "faces"):
            a, b = getattr(record, name), getattr(stored, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name


def test_every_category_once_in_data_set_order():
    indices = split_indices("test", 1)
    assert indices == sorted(indices) and len(indices) == len(CATEGORIES)
    assert sorted(CATEGORIES[i % len(CATEGORIES)] for i in indices) == sorted(CATEGORIES)


def test_bad_arguments_are_one_line_errors():
    with pytest.raises(DatasetError, match="unknown split 'tests'"):
        split_indices("tests", 1)
    with pytest.raises(DatasetError, match="per_category must be a positive integer"):
        split_indices("test", 0)
    with pytest.raises(DatasetError):
        split_indices("test", 1, categories=("teapot",))
