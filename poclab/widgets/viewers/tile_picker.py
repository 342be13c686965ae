"""Click tiles to hide them: a T^3 tile mask as T layers of T x T toggle buttons.

Token order and coordinates as everywhere in poclab (``docs/conventions.md``): token t = (i * T + j) * T + k for
tile (i, j, k) along x, y, z; +y is up. The picker shows one T x T grid per y-layer, the top layer (j = T - 1) first,
so the stack reads like the object from top to bottom; inside a layer, x grows to the right and z grows down the page
(toward a viewer looking from +z). A pressed button is a hidden (unknown) tile: mask True, as in MAE.
"""

from __future__ import annotations

from collections.abc import Callable

import ipywidgets
import numpy as np

from poclab.errors import MaskError
from poclab.widgets.viewers.base import Viewer
from poclab.widgets.viewers.tile_grid import check_tile_mask


class TilePicker(Viewer):
    """Toggle buttons, one per tile; ``mask`` is the (T^3,) bool mask they show (True = hidden).

    Args:
        mask: the initial mask (any array of T^3 zeros and ones in token order).
        on_change: called with the new mask after every click (and after :meth:`set_mask`).
    """

    def __init__(self, mask: np.ndarray, on_change: Callable[[np.ndarray], None] | None = None):
        flags, t = check_tile_mask(mask)
        self.tiles_per_axis = t
        self.buttons = [self._button(token, t) for token in range(t**3)]
        self._callbacks: list[Callable[[np.ndarray], None]] = [on_change] if on_change else []
        self._quiet = False  # set while set_mask writes many buttons, so callbacks run once, not T^3 times
        layers = []
        for j in reversed(range(t)):
            rows = [
                ipywidgets.HBox([self.buttons[(i * t + j) * t + k] for i in range(t)]) for k in range(t)
            ]
            layers.append(ipywidgets.VBox([ipywidgets.HTML(f"<small>layer y = {j}</small>"), *rows]))
        self.widget = ipywidgets.HBox(layers)
        self.set_mask(flags)

    def _button(self, token: int, t: int) -> ipywidgets.ToggleButton:
        i, j, k = token // (t * t), (token // t) % t, token % t
        button = ipywidgets.ToggleButton(
            value=False, tooltip=f"tile ({i}, {j}, {k})", layout=ipywidgets.Layout(width="28px", height="24px")
        )
        button.observe(self._clicked, names="value")
        return button

    @property
    def mask(self) -> np.ndarray:
        """(T^3,) bool in token order, True = hidden (unknown)."""
        return np.array([button.value for button in self.buttons], dtype=bool)

    def set_mask(self, mask: np.ndarray) -> None:
        """Press exactly the buttons of the hidden tiles of ``mask``."""
        flags, t = check_tile_mask(mask)
        if t != self.tiles_per_axis:
            raise MaskError(
                f"the mask is for {t}^3 tiles but this picker has {self.tiles_per_axis}^3; pass one of that size"
            )
        self._quiet = True
        try:
            for button, hidden in zip(self.buttons, flags):
                button.value = bool(hidden)
                button.button_style = "warning" if hidden else "info"
        finally:
            self._quiet = False
        self._notify()

    def on_change(self, callback: Callable[[np.ndarray], None]) -> None:
        """Call ``callback(mask)`` after every change."""
        self._callbacks.append(callback)

    def _clicked(self, change) -> None:
        change.owner.button_style = "warning" if change.new else "info"
        if not self._quiet:
            self._notify()

    def _notify(self) -> None:
        mask = self.mask
        for callback in self._callbacks:
            callback(mask)

    def __repr__(self) -> str:
        hidden = int(self.mask.sum())
        return f"TilePicker({len(self.buttons) - hidden} of {len(self.buttons)} tiles given)"
