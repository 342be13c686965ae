"""A slider along a path of SDF grids (a latent interpolation, the steps of an optimization) with its static twins.

:class:`PathViewer` shows, for the slider's position, the grid's zero-level surface in 3D, one slice of the grid and
a caption; moving the slider updates those widgets in place. Grids come from a callback, so they can be decoded
live, and each position is decoded once (the viewer keeps what it has shown).

:func:`plot_path` (surfaces at a few positions, side by side) and :func:`plot_path_scores` (scores along the path,
one line per method) are the static matplotlib figures for places where widgets do not render. Grids are (N, N, N)
SDFs over [-1, 1]^3 indexed [x, y, z], negative inside, +y up (``docs/conventions.md``); a single tile fills the cube.
"""

from __future__ import annotations

import html
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import ipywidgets
import numpy as np
from matplotlib.figure import Figure

from poclab.errors import PoclabError
from poclab.complete.shape_input import surface_mesh
from poclab.widgets.viewers.base import Viewer
from poclab.widgets.viewers.mesh_viewer import MeshViewer
from poclab.widgets.viewers.slice_viewer import SliceViewer
from poclab.widgets.plots.static import draw_mesh

PATH_COLOR = "#59a14f"


class PathViewer(Viewer):
    """A :class:`~ipywidgets.SelectionSlider` over ``positions`` driving a 3D surface, a slice and a caption.

    Args:
        grid_at: position -> (N, N, N) SDF grid (same N for every position).
        positions: the slider's stops (fractions of an interpolation, optimizer steps, ...), in order.
        label: the slider's description.
        caption: position -> one line of text under the views (e.g. the error there); None for no caption.
        value: the first position shown (default: the first one).
        size: side of the 3D canvas in pixels.
        tiles_per_axis: draw the tile borders on the slice.

    ``slider``, ``surface`` (a :class:`MeshViewer`), ``slices`` (a :class:`SliceViewer`) and ``caption`` (HTML)
    stay the same objects for the viewer's life.
    """

    def __init__(
        self,
        grid_at: Callable[[Any], np.ndarray],
        positions: Sequence,
        *,
        label: str = "position",
        caption: Callable[[Any], str] | None = None,
        value: Any = None,
        size: int = 340,
        tiles_per_axis: int | None = None,
    ):
        positions = list(positions)
        if not positions:
            raise PoclabError("a path viewer needs at least one position for its slider")
        self.grid_at = grid_at
        self.caption_at = caption
        self.label = label
        self._grids: dict[Any, np.ndarray] = {}
        first = positions[0] if value is None else value
        self.slider = ipywidgets.SelectionSlider(
            options=[(_format(p), p) for p in positions], value=first, description=label, continuous_update=False
        )
        self.surface = MeshViewer(width=size, height=size, color=PATH_COLOR)
        self.slices = SliceViewer(self.grid(first), tiles_per_axis=tiles_per_axis)
        self.caption = ipywidgets.HTML()
        self.slider.observe(lambda change: self._show(change.new), names="value")
        self.widget = ipywidgets.VBox(
            [self.slider, ipywidgets.HBox([self.surface.widget, self.slices.widget]), self.caption]
        )
        self._show(first)

    @property
    def value(self) -> Any:
        """The position shown."""
        return self.slider.value

    def show(self, value: Any) -> None:
        """Move the slider to ``value`` (one of the positions); the views follow."""
        self.slider.value = value

    def grid(self, value: Any) -> np.ndarray:
        """The grid at ``value``, computed by ``grid_at`` on first use."""
        if value not in self._grids:
            self._grids[value] = np.asarray(self.grid_at(value), dtype=np.float32)
        return self._grids[value]

    def _show(self, value: Any) -> None:
        grid = self.grid(value)
        self.surface.set_mesh(surface_mesh(grid))
        self.slices.set_sdf(grid)
        self.caption.value = html.escape(self.caption_at(value)) if self.caption_at else ""

    def __repr__(self) -> str:
        return f"PathViewer({self.label} {_format(self.value)}: {self.surface.buffers.face_count} faces)"


def plot_path(grids: Sequence[np.ndarray], titles: Sequence[str], rows: Sequence[str] | None = None) -> Figure:
    """The zero-level surfaces of grids along a path, side by side (several paths: one row each).

    ``grids`` is a sequence of (N, N, N) grids, or of such sequences (one per row, labelled by ``rows``); ``titles``
    name the columns (e.g. the fractions).
    """
    table = [list(grids)] if np.ndim(grids[0]) == 3 else [list(path) for path in grids]
    if any(len(path) != len(titles) for path in table):
        raise PoclabError(f"every path needs one grid per title ({len(titles)}), got {[len(p) for p in table]}")
    fig = Figure(figsize=(2.3 * len(titles), 2.4 * len(table)), layout="constrained")
    for r, path in enumerate(table):
        for c, grid in enumerate(path):
            ax = fig.add_subplot(len(table), len(titles), r * len(titles) + c + 1, projection="3d")
            ax.view_init(elev=20, azim=-60, vertical_axis="y")
            ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xticks=[], yticks=[], zticks=[])
            ax.set_box_aspect((1, 1, 1))
            draw_mesh(ax, surface_mesh(np.asarray(grid, dtype=np.float32)), PATH_COLOR)
            label = titles[c] if rows is None else f"{rows[r]}, {titles[c]}"
            ax.set_title(label, fontsize=8)
    return fig


def plot_path_scores(
    positions: Sequence[float], scores: Mapping[str, Sequence[float]], ylabel: str, title: str = "",
    xlabel: str = "position on the path",
) -> Figure:
    """One line per method: ``scores[name]`` (one value per position) against ``positions``."""
    fig = Figure(figsize=(5.4, 3.4), layout="constrained")
    ax = fig.add_subplot()
    for name, values in scores.items():
        ax.plot(positions, values, marker="o", markersize=3, label=name)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def _format(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)
