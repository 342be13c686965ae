"""The path viewer follows its slider in place; the static path figures and the text table."""

from __future__ import annotations

import pytest

from completion_helpers import sphere_grid
from poclab.errors import PoclabError
from poclab.complete.shape_input import surface_mesh
from poclab.widgets.viewers.path_viewer import PathViewer, plot_path, plot_path_scores
from poclab.widgets.plots.tables import text_table

RADII = {0.0: 0.3, 0.5: 0.45, 1.0: 0.6}


def test_moving_the_slider_swaps_the_surface_slice_and_caption_in_the_same_widgets():
    calls = []

    def grid_at(s):
        calls.append(s)
        return sphere_grid(24, RADII[s])

    viewer = PathViewer(grid_at, list(RADII), label="t", caption=lambda s: f"radius {RADII[s]}")
    surface, image = viewer.surface.mesh, viewer.slices.image
    first_faces, first_png = viewer.surface.buffers.face_count, image.value
    assert first_faces == len(surface_mesh(sphere_grid(24, 0.3)).faces)
    viewer.show(1.0)
    assert viewer.surface.mesh is surface and viewer.slices.image is image
    assert viewer.surface.buffers.face_count == len(surface_mesh(sphere_grid(24, 0.6)).faces) != first_faces
    assert image.value != first_png and viewer.caption.value == "radius 0.6"
    viewer.show(0.0)
    assert calls == [0.0, 1.0]  # each position is computed once
    assert repr(viewer) == f"PathViewer(t 0: {first_faces} faces)"


def test_a_path_viewer_needs_positions():
    with pytest.raises(PoclabError, match="at least one position"):
        PathViewer(lambda s: None, [])


def test_static_path_figures_have_one_panel_per_grid_and_one_line_per_method():
    grids = [sphere_grid(16, r) for r in (0.3, 0.6)]
    assert len(plot_path(grids, ["a", "b"]).axes) == 2
    assert len(plot_path([grids, grids], ["a", "b"], rows=["x", "y"]).axes) == 4
    with pytest.raises(PoclabError, match="one grid per title"):
        plot_path(grids, ["a"])
    fig = plot_path_scores([0, 1], {"one": [1, 2], "two": [2, 1]}, "error")
    assert len(fig.axes[0].lines) == 2


def test_text_table_aligns_columns_and_marks_missing_values():
    table = text_table({"first": {"a": 1.0, "b": None}, "second row": {"a": float("inf"), "b": 0.123456}}, digits=3)
    lines = table.splitlines()
    assert lines[0].split() == ["a", "b"] and set(lines[1]) == {"-"}
    assert lines[2].split() == ["first", "1.000", "-"] and lines[3].split() == ["second", "row", "inf", "0.123"]
    assert len({len(line) for line in lines[2:]}) == 1  # right-aligned numbers: equal line lengths
    with pytest.raises(PoclabError, match="at least one row"):
        text_table({})
