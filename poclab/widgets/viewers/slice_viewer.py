"""An interactive SDF slice viewer: axis and position sliders over a diverging colour map with the zero level drawn.

The picture is rendered by matplotlib (:func:`poclab.widgets.plots.static.draw_sdf_slice`, the same code as the static
fallback) into PNG bytes that replace the value of one ``ipywidgets.Image``: moving a slider changes that image in
place, it never creates a new widget or figure.
"""

from __future__ import annotations

import io

import ipywidgets
import numpy as np
from matplotlib.figure import Figure

from poclab.errors import SDFError
from poclab.widgets.viewers.base import Viewer
from poclab.widgets.plots.static import AXIS_NAMES, check_sdf_grid, draw_sdf_slice


def figure_png(fig: Figure, dpi: int = 90) -> bytes:
    """PNG bytes of a matplotlib figure."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


class SliceViewer(Viewer):
    """Slices of an (N, N, N) SDF grid, chosen with an axis toggle and a position slider.

    Args:
        sdf: (N, N, N) grid over [-1, 1]^3 indexed [x, y, z], negative inside.
        axis, index: the first slice shown (default: across z, through the middle).
        level: the iso-level drawn as a contour; ``level_slider=True`` adds a slider for it.
        tiles_per_axis: draw the tile borders of a T^3 tiling over the slice.

    ``image``, ``axis_buttons``, ``index_slider`` and ``level_slider`` (or None) are the ipywidgets it updates.
    """

    def __init__(
        self,
        sdf: np.ndarray,
        *,
        axis: int = 2,
        index: int | None = None,
        level: float = 0.0,
        level_slider: bool = False,
        tiles_per_axis: int | None = None,
        dpi: int = 80,
    ):
        self.sdf = check_sdf_grid(sdf)
        n = self.sdf.shape[0]
        self.tiles_per_axis = tiles_per_axis
        self.highlight_tile: tuple[int, int, int] | None = None
        self.dpi = dpi
        self.axis_buttons = ipywidgets.ToggleButtons(
            options=[(name, a) for a, name in enumerate(AXIS_NAMES)], value=axis, description="slice across"
        )
        self.index_slider = ipywidgets.IntSlider(value=n // 2 if index is None else index, min=0, max=n - 1,
                                                 description="index", continuous_update=False)
        self.level_slider = None
        if level_slider:
            low, high = float(self.sdf.min()), float(self.sdf.max())
            self.level_slider = ipywidgets.FloatSlider(
                value=level, min=low, max=high, step=(high - low) / 200, description="level", continuous_update=False
            )
        self._level = level
        self.image = ipywidgets.Image(format="png")
        controls = [self.axis_buttons, self.index_slider] + ([self.level_slider] if self.level_slider else [])
        for control in controls:
            control.observe(self._redraw, names="value")
        self.widget = ipywidgets.VBox([*controls, self.image])
        self._redraw()

    @property
    def level(self) -> float:
        """The iso-level drawn as the contour."""
        return float(self.level_slider.value) if self.level_slider else self._level

    def set_sdf(self, sdf: np.ndarray) -> None:
        """Show another grid of the same resolution, keeping the current slice."""
        grid = check_sdf_grid(sdf)
        if grid.shape != self.sdf.shape:
            raise SDFError(f"new grid has shape {grid.shape}, the viewer shows {self.sdf.shape}; keep the resolution")
        self.sdf = grid
        self._redraw()

    def set_highlight(self, tile: tuple[int, int, int] | None) -> None:
        """Frame tile (i, j, k) wherever the slice passes through it (None: no frame)."""
        self.highlight_tile = None if tile is None else tuple(int(c) for c in tile)
        self._redraw()

    def figure(self) -> Figure:
        """The current slice as a static matplotlib figure."""
        fig = Figure(figsize=(4.6, 3.8), layout="constrained")
        draw_sdf_slice(
            fig.add_subplot(),
            self.sdf,
            self.axis_buttons.value,
            self.index_slider.value,
            level=self.level,
            tiles_per_axis=self.tiles_per_axis,
            highlight_tile=self.highlight_tile,
        )
        return fig

    def _redraw(self, change=None) -> None:
        self.image.value = figure_png(self.figure(), self.dpi)

    def __repr__(self) -> str:
        n = self.sdf.shape[0]
        return f"SliceViewer({n}^3 grid, axis {AXIS_NAMES[self.axis_buttons.value]}, index {self.index_slider.value})"
