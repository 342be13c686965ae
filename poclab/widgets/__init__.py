"""Notebook viewers: interactive pythreejs/ipywidgets views with static matplotlib fallbacks.

Every viewer takes numpy arrays or meshes in cube units ([-1, 1]^3, +y up, arrays indexed [x, y, z]) and updates
in place: a slider callback changes buffer contents or an image value, never makes a new widget. Every view that
matters has a static twin in :mod:`poclab.widgets.static` for places where widgets do not render.

Importing this package is cheap: the viewers (and pythreejs, ipywidgets, matplotlib) load on first use.
"""

from __future__ import annotations

import importlib

from poclab.widgets.errors import ErrorLine, show_errors

_LAZY = {
    "Viewer": "base",
    "Row": "base",
    "row": "base",
    "column": "base",
    "MeshViewer": "mesh_viewer",
    "linked_viewers": "mesh_viewer",
    "SliceViewer": "slice_viewer",
    "TileGridViewer": "tile_grid",
    "TileOverlay": "tile_grid",
    "tile_cubes": "tile_grid",
    "PointsViewer": "points_viewer",
    "MaskViewer": "mask_viewer",
    "known_surface": "mask_viewer",
    "plot_sdf_slice": "static",
    "plot_sdf_slices": "static",
    "plot_mesh": "static",
    "plot_tile_mask": "static",
    "plot_tile_samples": "static",
    "ComparisonViewer": "comparison",
    "plot_comparison": "comparison",
    "TilePicker": "tile_picker",
    "PathViewer": "path_viewer",
    "plot_path": "path_viewer",
    "plot_path_scores": "path_viewer",
    "LossPlot": "training_plot",
    "plot_losses": "training_plot",
    "plot_evaluation": "evaluation_plots",
    "plot_metric_by_task": "evaluation_plots",
    "plot_metric_by_category": "evaluation_plots",
    "plot_cd_by_tile": "tile_shares",
    "plot_rescue": "rescue_plot",
    "text_table": "tables",
    "save_upload": "upload",
}

__all__ = ["ErrorLine", "show_errors", *_LAZY]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'poclab.widgets' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"poclab.widgets.{_LAZY[name]}"), name)
    globals()[name] = value
    return value
