"""Tests for the helpers behind the completion notebooks: cut-plane masks, single-shape comparisons, the comparison
viewer, the tile picker and mesh uploads."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from matplotlib.figure import Figure

from completion_helpers import small_completer, sphere_grid, with_surface
from poclab.errors import MaskError, MeshError
from poclab.geometry.grid import Normalization
from poclab.geometry.metrics import MetricConfig, compute_metrics
from poclab.geometry.mesh_io import load_mesh
from poclab.models.cut_plane import cut_plane_mask, plane_normal, tilted_normal
from poclab.models.masks import task_mask
from poclab.evaluate.compare import INPUT_ONLY_ROW, SLT_ROW, compare, named_shape_grid, shape_names
from poclab.complete.shape_input import partial_sdf, surface_mesh
from poclab.widgets.viewers.comparison import ComparisonViewer, latency_line, plot_comparison
from poclab.widgets.viewers.tile_picker import TilePicker
from poclab.widgets.viewers.upload import save_upload


# --- cut-plane masks ---------------------------------------------------------------------------------------------

def reference_plane_mask(t: int, normal, offset: float) -> np.ndarray:
    """Slow and obvious: loop over tiles, tile (i, j, k) centre at -1 + (c + 0.5) * 2 / t."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    mask = np.zeros(t**3, bool)
    for i in range(t):
        for j in range(t):
            for k in range(t):
                centre = np.array([-1 + (c + 0.5) * 2 / t for c in (i, j, k)])
                mask[(i * t + j) * t + k] = not centre @ n < offset
    return mask


def test_plane_through_the_middle_is_the_half_task():
    np.testing.assert_array_equal(cut_plane_mask(4, "y", 0.0), task_mask("Half", 4))


@pytest.mark.parametrize("seed", range(5))
def test_cut_plane_mask_matches_reference_for_any_plane(seed):
    rng = np.random.default_rng(seed)
    normal, offset = rng.normal(size=3), float(rng.uniform(-0.8, 0.8))
    np.testing.assert_array_equal(cut_plane_mask(4, normal, offset), reference_plane_mask(4, normal, offset))


def test_mask_changes_only_when_the_plane_passes_tile_centres():
    # Layer centres along y sit at -0.75, -0.25, 0.25, 0.75 for 4 tiles.
    np.testing.assert_array_equal(cut_plane_mask(4, "y", 0.01), cut_plane_mask(4, "y", 0.24))
    assert (~cut_plane_mask(4, "y", 0.26)).sum() == 48
    assert cut_plane_mask(4, "y", -1.0).all() and not cut_plane_mask(4, "y", 1.0).any()
    # The flipped normal gives the top instead: the complement of "below y = 0".
    np.testing.assert_array_equal(cut_plane_mask(4, "-y", 0.0), ~cut_plane_mask(4, "y", 0.0))


def test_tilted_normal_rotates_toward_the_second_axis():
    np.testing.assert_allclose(tilted_normal("y", 90.0, "x"), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(tilted_normal("y", 30.0, "z")), 1.0)
    with pytest.raises(MaskError, match="perpendicular"):
        tilted_normal("y", 10.0, "y")


@pytest.mark.parametrize("bad", ["w", (0, 0, 0), (1, 2), (np.nan, 0, 1)])
def test_bad_plane_normals_are_one_line_mask_errors(bad):
    with pytest.raises(MaskError):
        plane_normal(bad)


# --- single-shape comparison -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sphere():
    return sphere_grid(32, 0.55, center=(0.05, -0.1, 0.0))


def test_input_only_with_every_tile_given_is_the_ground_truth(sphere):
    # 50k samples space about 0.009 apart on this sphere, well under the F1 threshold 0.02.
    comparison = compare(small_completer(), sphere, np.zeros(64, bool), points=50_000)
    baseline = comparison.metrics[INPUT_ONLY_ROW]
    assert baseline["iou"] == 1.0 and baseline["f1"] > 0.97 and baseline["hd"] < 0.03
    assert len(comparison.partial.faces) == len(comparison.ground_truth.faces)


def test_comparison_scores_like_compute_metrics_and_shows_only_given_tiles(sphere):
    mask = task_mask("Half", 4)
    completer = with_surface(small_completer(), sphere, mask)
    comparison = compare(completer, sphere, mask, points=4000, seed=3)
    gt = surface_mesh(sphere)
    expected = compute_metrics(comparison.result.mesh, gt, comparison.partial, comparison.result.sdf, sphere,
                               MetricConfig(points=4000, seed=3))
    assert comparison.metrics[SLT_ROW] == expected
    assert comparison.partial.vertices[:, 1].max() < 0.05  # the bottom half only (faces end at the tile border y=0)
    base = partial_sdf(sphere, mask, 8)
    assert comparison.metrics[INPUT_ONLY_ROW]["iou"] == pytest.approx(
        np.count_nonzero((base < 0) & (sphere < 0)) / np.count_nonzero((base < 0) | (sphere < 0)))
    table = comparison.metrics_table().splitlines()
    assert table[0].split() == ["method", "IOU", "F1", "CD", "HD", "NC", "IN%", "CMP", "UHD"]
    assert table[2].startswith(SLT_ROW)
    assert comparison.latency_ms == comparison.result.timings["total"] > 0


def test_empty_completion_shows_inf_in_the_table(sphere):
    completer = small_completer()
    completer.keep_given = "predicted"  # every tile decoded by the untrained model, none kept from the input
    comparison = compare(completer, sphere, task_mask("Half", 4), points=2000)
    if len(comparison.result.mesh.faces):  # random weights decode to one sign; make sure that is what we test
        pytest.fail("expected the untrained model's completion to be empty")
    assert "inf" in comparison.metrics_table().splitlines()[2]


def test_export_goes_back_to_the_source_frame(tmp_path, sphere):
    mask = task_mask("R75", 4)
    completer = with_surface(small_completer(), sphere, mask)
    normalization = Normalization(center=(10.0, 0.0, -2.0), scale=0.5)
    comparison = compare(completer, sphere, mask, normalization=normalization, points=2000)
    world = load_mesh(comparison.export(tmp_path / "completed.ply"))
    cube = load_mesh(comparison.export(tmp_path / "cube.obj", world=False))
    np.testing.assert_allclose(world.bounds, normalization.invert(cube.bounds), atol=1e-4)
    with pytest.raises(MeshError, match="does not exist"):
        comparison.export(tmp_path / "missing" / "x.obj")


def test_grid_without_surface_is_rejected():
    with pytest.raises(MeshError, match="no surface"):
        compare(small_completer(), np.ones((32, 32, 32), np.float32), task_mask("Half", 4))


def test_named_shapes_synthetic_and_unknown():
    grid = named_shape_grid("chair", 32, seed=1)
    assert grid.sdf.shape == (32, 32, 32) and grid.sdf.min() < 0 < grid.sdf.max() and grid.normalization is None
    names = shape_names()
    assert "chair" in names and "real:bunny" in names and len(set(names)) == len(names)
    assert named_shape_grid("airplane", 32).source.name == "airplane-seed0"  # the category, not the real airplane
    real = named_shape_grid("real:ant", 32)
    np.testing.assert_array_equal(real.sdf, named_shape_grid("ant", 32).sdf)
    assert real.source.name == "ant.ply" and real.normalization is not None
    with pytest.raises(MeshError, match="unknown shape 'teapot'"):
        named_shape_grid("teapot", 32)


# --- widgets -----------------------------------------------------------------------------------------------------

def test_comparison_viewer_updates_in_place(sphere):
    completer = with_surface(small_completer(), sphere, task_mask("Half", 4))
    first = compare(completer, sphere, task_mask("Half", 4), points=2000)
    second = compare(completer, sphere, task_mask("R75", 4), points=2000)
    viewer = ComparisonViewer(first, size=120)
    panels, meshes, box = viewer.panels, [p.mesh for p in viewer.panels], viewer.widget
    viewer.show(second)
    assert viewer.panels is panels and viewer.widget is box and all(p.mesh is m for p, m in zip(panels, meshes))
    counts = [p.buffers.face_count for p in viewer.panels]
    assert counts == [len(second.partial.faces), len(second.result.mesh.faces), len(second.ground_truth.faces)]
    assert f"{second.result.timings['slt']:.1f} ms" in viewer.latency.value
    assert SLT_ROW in viewer.table.value and repr(viewer).startswith("ComparisonViewer(input (given tiles): ")
    assert viewer.panels[0].camera is viewer.panels[1].camera is viewer.panels[2].camera  # one shared camera
    figure = plot_comparison(second, title="R75")
    assert isinstance(figure, Figure) and len(figure.axes) == 3


def test_latency_line_puts_the_slt_pass_first():
    line = latency_line(dict(encode=1.0, slt=2.5, decode=3.0, marching_cubes=4.0, total=10.5))
    assert line.startswith("one SLT forward pass: 2.5 ms; total 10.5 ms") and "marching cubes 4.0" in line


def test_tile_picker_buttons_map_to_tokens():
    seen = []
    picker = TilePicker(task_mask("Half", 4), on_change=seen.append)
    assert len(seen) == 1 and repr(picker) == "TilePicker(32 of 64 tiles given)"
    # The first layer shown is the top one (j = 3); its row k, column i is tile (i, 3, k).
    top_layer = picker.widget.children[0]
    button = top_layer.children[1 + 2].children[1]  # row k = 2, column i = 1
    assert button is picker.buttons[(1 * 4 + 3) * 4 + 2] and button.value  # a top tile: hidden in Half
    button.value = False
    expected = task_mask("Half", 4)
    expected[(1 * 4 + 3) * 4 + 2] = False
    np.testing.assert_array_equal(seen[-1], expected)
    picker.set_mask(np.zeros(64, bool))
    assert len(seen) == 3 and not picker.mask.any()  # set_mask notifies once, not per button
    with pytest.raises(MaskError):
        picker.set_mask(np.zeros(8, bool))


def test_save_upload_round_trips_and_stays_in_its_directory(tmp_path, sphere_mesh):
    data = sphere_mesh.export(file_type="ply")
    path = save_upload(({"name": "../../escape.ply", "content": memoryview(data)},), tmp_path)
    assert path == tmp_path / "escape.ply"
    np.testing.assert_allclose(load_mesh(path).bounds, sphere_mesh.bounds, atol=1e-6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["escape.ply"]  # no temporary file left behind
    with pytest.raises(MeshError, match="no file uploaded"):
        save_upload((), tmp_path)
    with pytest.raises(MeshError, match="not a mesh file"):
        save_upload(({"name": "notes.txt", "content": b"hi"},), tmp_path)
    assert isinstance(sphere_mesh, trimesh.Trimesh)
