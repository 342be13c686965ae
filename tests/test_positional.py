"""The fixed 3D sinusoidal positional encoding against a plain-Python reference."""

import math

import numpy as np
import pytest
import torch

from poclab.geometry.tiles import tile_coords
from poclab.models.positional import sinusoidal_encoding_3d


def reference_encoding(coords, channels):
    """One number at a time: per axis c = 2 ceil(D/6) channels, sin block then cos block, axes x, y, z, cut to D."""
    c = 2 * math.ceil(channels / 6)
    rows = []
    for point in coords:
        row = []
        for axis in range(3):
            freqs = [10000.0 ** (-(2 * m) / c) for m in range(c // 2)]
            row += [math.sin(point[axis] * f) for f in freqs] + [math.cos(point[axis] * f) for f in freqs]
        rows.append(row[:channels])
    return np.array(rows)


@pytest.mark.parametrize("channels", [6, 7, 512, 4096])
def test_matches_reference(channels):
    coords = tile_coords(4)
    got = sinusoidal_encoding_3d(coords, channels)
    assert got.shape == (64, channels) and got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), reference_encoding(coords, channels), atol=1e-6)


def test_origin_is_sin_zero_cos_one_and_rows_are_distinct():
    enc = sinusoidal_encoding_3d(tile_coords(4), 96).numpy()  # 32 channels per axis
    origin = enc[0]
    for axis in range(3):
        block = origin[axis * 32 : (axis + 1) * 32]
        np.testing.assert_allclose(block[:16], 0.0, atol=1e-7)
        np.testing.assert_allclose(block[16:], 1.0, atol=1e-7)
    distances = np.linalg.norm(enc[:, None] - enc[None], axis=-1)
    assert (distances + np.eye(64) * 10).min() > 0.1  # every tile position is told apart
    assert np.abs(enc).max() <= 1.0


def test_each_axis_block_depends_only_on_its_coordinate():
    coords = np.array([[1, 2, 3], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    enc = sinusoidal_encoding_3d(coords, 60).numpy()  # 20 channels per axis
    for axis in range(3):
        sl = slice(axis * 20, (axis + 1) * 20)
        np.testing.assert_allclose(enc[0, sl], enc[axis + 1, sl], atol=1e-7)


def test_bad_coords_shape():
    with pytest.raises(ValueError, match=r"\[T, 3\]"):
        sinusoidal_encoding_3d(np.zeros((4, 2)), 12)
