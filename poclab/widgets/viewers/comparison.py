"""Input, completion and ground truth in three 3D viewers whose cameras move together, with latency and metrics.

:class:`ComparisonViewer` shows a :class:`poclab.evaluate.compare.Comparison` (anything with ``partial``,
``result.mesh``, ``ground_truth``, ``result.timings`` and ``metrics_table()``); :meth:`ComparisonViewer.show`
swaps all three surfaces and both texts in place, so a slider callback never makes a new widget.
:func:`plot_comparison` is the static matplotlib twin. Meshes are in cube coordinates, +y up (``docs/conventions.md``).
"""

from __future__ import annotations

import html

import ipywidgets
from matplotlib.figure import Figure

from poclab.widgets.viewers.base import Viewer
from poclab.widgets.viewers.mesh_viewer import MeshViewer
from poclab.widgets.plots.static import KNOWN_COLOR, draw_mesh

PANELS = ("input (given tiles)", "completion", "ground truth")
PANEL_COLORS = (KNOWN_COLOR, "#59a14f", "#8fa8c8")


def latency_line(timings: dict[str, float]) -> str:
    """``timings`` (milliseconds per stage, as in CompletionResult) as one line, the SLT's single pass first."""
    stages = ("encode", "decode", "marching_cubes")
    parts = ", ".join(f"{stage.replace('_', ' ')} {timings[stage]:.1f}" for stage in stages if stage in timings)
    return f"one SLT forward pass: {timings['slt']:.1f} ms; total {timings['total']:.1f} ms ({parts} ms)"


def comparison_meshes(comparison) -> tuple:
    """The (input, completion, ground truth) meshes of a comparison, in panel order."""
    return comparison.partial, comparison.result.mesh, comparison.ground_truth


class ComparisonViewer(Viewer):
    """Three linked :class:`MeshViewer` panels (input, completion, ground truth) above a latency line and a table.

    Attributes ``panels`` (the three viewers), ``latency`` and ``table`` (HTML widgets) stay the same objects.
    """

    def __init__(self, comparison=None, *, size: int = 300):
        self.panels = tuple(
            MeshViewer(width=size, height=size, color=color, title=title) for title, color in zip(PANELS, PANEL_COLORS)
        )
        for other in self.panels[1:]:
            self.panels[0].link_camera(other)
        self.latency = ipywidgets.HTML()
        self.table = ipywidgets.HTML()
        self.widget = ipywidgets.VBox(
            [ipywidgets.HBox([panel.widget for panel in self.panels]), self.latency, self.table]
        )
        if comparison is not None:
            self.show(comparison)

    def show(self, comparison) -> None:
        """Display another comparison in the same widgets."""
        for panel, mesh in zip(self.panels, comparison_meshes(comparison)):
            panel.set_mesh(mesh)
        self.latency.value = html.escape(latency_line(comparison.result.timings))
        self.table.value = f"<pre style='margin:0'>{html.escape(comparison.metrics_table())}</pre>"

    def __repr__(self) -> str:
        return "ComparisonViewer(" + ", ".join(
            f"{title}: {panel.buffers.face_count} faces" for title, panel in zip(PANELS, self.panels)
        ) + ")"


def plot_comparison(comparison, title: str = "") -> Figure:
    """Static figure: input, completion and ground truth side by side in the cube, the same view for all three."""
    fig = Figure(figsize=(11, 3.9), layout="constrained")
    for position, (name, color, mesh) in enumerate(zip(PANELS, PANEL_COLORS, comparison_meshes(comparison))):
        ax = fig.add_subplot(1, 3, position + 1, projection="3d")
        ax.view_init(elev=20, azim=-60, vertical_axis="y")
        ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xlabel="x", ylabel="y", zlabel="z")
        ax.set_box_aspect((1, 1, 1))
        draw_mesh(ax, mesh, color)
        ax.set_title(f"{name}: {len(mesh.faces)} faces", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
