"""A gallery of sampled completions: the SLT's mean completion beside K samples, in linked 3D views.

:class:`SampleGallery` shows one mesh per panel with one shared camera (orbit one, all turn);
:meth:`SampleGallery.show` swaps every panel's surface in place, so that a seed slider redraws without new
widgets. :func:`plot_samples` is its static twin (matplotlib, the same view in every panel).
"""

from __future__ import annotations

from typing import Sequence

import trimesh
from matplotlib.figure import Figure

from poclab.widgets.plots.static import draw_mesh
from poclab.widgets.viewers.base import Row, Viewer
from poclab.widgets.viewers.mesh_viewer import MeshViewer, linked_viewers

MEAN_COLOR, SAMPLE_COLOR = "#8fa8c8", "#d9a066"  # the SLT's mean in the completion colour, samples in another


def gallery_colors(titles: Sequence[str]) -> list[str]:
    """The mean's colour for a panel titled "mean ...", the samples' for the others."""
    return [MEAN_COLOR if title.lower().startswith("mean") else SAMPLE_COLOR for title in titles]


class SampleGallery(Viewer):
    """Panels of meshes with titles, side by side, one camera for all.

    Args:
        meshes: the meshes to show (cube units), e.g. the mean completion then K samples.
        titles: one caption per mesh.
        size: each canvas's side in pixels.
    """

    def __init__(self, meshes: Sequence[trimesh.Trimesh], titles: Sequence[str], size: int = 220) -> None:
        if len(meshes) != len(titles) or not meshes:
            raise ValueError(f"a gallery needs one title per mesh and at least one mesh, got {len(meshes)} meshes "
                             f"and {len(titles)} titles")
        self.viewers = [MeshViewer(mesh, width=size, height=size, color=color, title=title)
                        for mesh, title, color in zip(meshes, titles, gallery_colors(titles))]
        self.row: Row = linked_viewers(*self.viewers)
        self.widget = self.row.widget

    def show(self, meshes: Sequence[trimesh.Trimesh]) -> None:
        """Put ``meshes`` (as many as panels) into the panels, in place."""
        if len(meshes) != len(self.viewers):
            raise ValueError(f"this gallery has {len(self.viewers)} panels, got {len(meshes)} meshes")
        for viewer, mesh in zip(self.viewers, meshes):
            viewer.set_mesh(mesh)

    def __repr__(self) -> str:
        faces = ", ".join(str(v.buffers.face_count) for v in self.viewers)
        return f"SampleGallery({len(self.viewers)} panels; faces {faces})"


def plot_samples(meshes: Sequence[trimesh.Trimesh], titles: Sequence[str], title: str = "") -> Figure:
    """Static figure: one panel per mesh in the cube, the same view for all."""
    fig = Figure(figsize=(2.6 * len(meshes), 2.9), layout="constrained")
    for position, (mesh, name, color) in enumerate(zip(meshes, titles, gallery_colors(titles))):
        ax = fig.add_subplot(1, len(meshes), position + 1, projection="3d")
        ax.view_init(elev=20, azim=-60, vertical_axis="y")
        ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xticks=[], yticks=[], zticks=[])
        ax.set_box_aspect((1, 1, 1))
        draw_mesh(ax, mesh, color)
        ax.set_title(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
