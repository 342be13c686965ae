"""A static figure of where a Chamfer distance comes from: each tile's share, layer by layer.

It draws the two arrays of :func:`poclab.geometry.chamfer_by_tile.chamfer_by_tile` (completion -> ground truth,
which spurious parts raise, and ground truth -> completion, which missing parts raise) as one row each, with one
panel per layer of tiles along y (up, ``docs/conventions.md``): panel j shows the tiles (i, j, k) with x across and
z down. Given tiles (``mask`` False) are marked with a dot, so a share in a given tile reads as a seam.

Built without pyplot (nothing global is left open), like :mod:`poclab.widgets.plots.static`.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from poclab.errors import PoclabError

DIRECTIONS = ("completion -> truth", "truth -> completion")


def tile_layers(shares: np.ndarray) -> np.ndarray:
    """(T^3,) shares in token order -> (T, T, T) indexed [j, k, i]: layer j (y), then rows z and columns x."""
    shares = np.asarray(shares, dtype=np.float64).reshape(-1)
    t = round(len(shares) ** (1.0 / 3.0))
    if t**3 != len(shares) or t < 1:
        raise PoclabError(f"{len(shares)} shares do not form a cubic tile grid; pass one per tile (T^3 of them)")
    return shares.reshape(t, t, t).transpose(1, 2, 0)  # [i, j, k] -> [j, k, i]


def plot_cd_by_tile(to_truth: np.ndarray, to_completion: np.ndarray, mask: np.ndarray | None = None,
                    title: str = "") -> Figure:
    """Two rows of T panels: each tile's share of the CD per direction, on one colour scale (x 1000, like CD).

    ``mask`` (T^3,) bool, True = unknown, marks the given tiles with a dot. An infinite share (an empty completion)
    is drawn at the top of the scale.
    """
    layers = [tile_layers(to_truth), tile_layers(to_completion)]
    if layers[0].shape != layers[1].shape:
        raise PoclabError(f"the two directions have {to_truth.size} and {to_completion.size} shares; pass one per "
                          "tile for both")
    t = layers[0].shape[0]
    given = None if mask is None else tile_layers(np.asarray(mask, dtype=float)) == 0  # mask True = unknown
    finite = np.concatenate([x[np.isfinite(x)] for x in layers])
    top = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    fig = Figure(figsize=(2.0 * t + 0.8, 4.4), layout="constrained")
    axes = fig.subplots(2, t, squeeze=False)
    for row, (name, layer) in enumerate(zip(DIRECTIONS, layers)):
        for j in range(t):
            ax = axes[row, j]
            image = ax.imshow(np.minimum(layer[j], top), vmin=0.0, vmax=top, cmap="magma_r")
            if given is not None:
                kk, ii = np.nonzero(given[j])
                ax.scatter(ii, kk, s=8, color="#2a9d8f", label="given")
            ax.set_xticks(range(t), [f"i={i}" for i in range(t)], fontsize=7)
            ax.set_yticks(range(t), [f"k={k}" for k in range(t)], fontsize=7)
            ax.set_title(f"layer j={j}" if row == 0 else "", fontsize=8)
        axes[row, 0].set_ylabel(f"{name}\n(sum {np.sum(layer):.3g})", fontsize=8)
    fig.colorbar(image, ax=axes, shrink=0.8, label="share of CD (x 1000)")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
