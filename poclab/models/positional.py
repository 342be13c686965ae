"""Fixed 3D sinusoidal positional encoding of integer tile coordinates.

The SLT concatenates this encoding to every token so that the transformer knows where in the tile grid each token
sits, masked tokens included. The layout follows the widely used ``positional_encodings`` convention for 3D
inputs: each of the three axes (x, y, z, in that order) gets ``c = 2 * ceil(channels / 6)`` channels, the first half
``sin(pos * w_m)`` and the second half ``cos(pos * w_m)`` with frequencies ``w_m = 10000 ** (-2m / c)``,
m = 0..c/2-1; the three blocks are concatenated and the result is cut to ``channels`` (the last axis loses a few
channels when ``channels`` is not a multiple of 6, e.g. 4096 = 3 * 1366 - 2).
"""

from __future__ import annotations

import math

import numpy as np
import torch


def sinusoidal_encoding_3d(coords: np.ndarray | torch.Tensor, channels: int) -> torch.Tensor:
    """Encode positions ``coords`` [T, 3] (tile units, any real values) as a float32 tensor [T, channels]."""
    coords = torch.as_tensor(np.asarray(coords), dtype=torch.float64)
    if coords.ndim != 2 or coords.shape[1] != 3:
        raise ValueError(f"coords must have shape [T, 3], got {tuple(coords.shape)}")
    if channels <= 0:
        raise ValueError(f"channels must be positive, got {channels}")
    per_axis = 2 * math.ceil(channels / 6)
    frequencies = 10000.0 ** (-torch.arange(0, per_axis, 2, dtype=torch.float64) / per_axis)  # [c/2]
    blocks = []
    for axis in range(3):
        angles = coords[:, axis, None] * frequencies  # [T, c/2]
        blocks.append(torch.cat([torch.sin(angles), torch.cos(angles)], dim=1))  # [T, c]
    return torch.cat(blocks, dim=1)[:, :channels].float()  # [T, channels]
