"""Notebook viewers: interactive pythreejs/ipywidgets views with static matplotlib fallbacks.

Every viewer takes numpy arrays or meshes in cube units ([-1, 1]^3, +y up, arrays indexed [x, y, z]) and updates
in place: a slider callback changes buffer contents or an image value, never makes a new widget. Every view that
matters has a static twin in :mod:`poclab.widgets.plots.static` for places where widgets do not render.

Importing this package is cheap: the viewers (and pythreejs, ipywidgets, matplotlib) load on first use.
"""

from __future__ import annotations

import importlib

from poclab.widgets.errors import ErrorLine, show_errors

_LAZY = {
    "Viewer": "viewers.base",
    "Row": "viewers.base",
    "row": "viewers.base",
    "column": "viewers.base",
    "MeshViewer": "viewers.mesh_viewer",
    "linked_viewers": "viewers.mesh_viewer",
    "SliceViewer": "viewers.slice_viewer",
    "TileGridViewer": "viewers.tile_grid",
    "TileOverlay": "viewers.tile_grid",
    "tile_cubes": "viewers.tile_grid",
    "PointsViewer": "viewers.points_viewer",
    "MaskViewer": "viewers.mask_viewer",
    "known_surface": "viewers.mask_viewer",
    "plot_sdf_slice": "plots.static",
    "plot_sdf_slices": "plots.static",
    "plot_mesh": "plots.static",
    "plot_tile_mask": "plots.static",
    "plot_tile_samples": "plots.static",
    "ComparisonViewer": "viewers.comparison",
    "plot_comparison": "viewers.comparison",
    "TilePicker": "viewers.tile_picker",
    "SampleGallery": "viewers.sample_gallery",
    "plot_samples": "viewers.sample_gallery",
    "PathViewer": "viewers.path_viewer",
    "plot_path": "viewers.path_viewer",
    "plot_path_scores": "viewers.path_viewer",
    "LossPlot": "plots.training_plot",
    "plot_losses": "plots.training_plot",
    "plot_evaluation": "plots.evaluation_plots",
    "plot_metric_by_task": "plots.evaluation_plots",
    "plot_metric_by_category": "plots.evaluation_plots",
    "plot_cd_by_tile": "plots.tile_shares",
    "text_table": "plots.tables",
    "save_upload": "viewers.upload",
}

__all__ = ["ErrorLine", "show_errors", *_LAZY]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'poclab.widgets' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"poclab.widgets.{_LAZY[name]}"), name)
    globals()[name] = value
    return value
