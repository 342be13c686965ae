"""`poclab metrics`: meshes and SDF files in, every metric out (table or JSON); bad input gives one line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import sphere_at, sphere_sdf_grid
from poclab.cli import main
from poclab.geometry.metrics import METRIC_NAMES


def write_sphere(path, radius, center=(0.0, 0.0, 0.0)):
    sphere_at(radius, center, subdivisions=4).export(path)
    return path


def write_sphere_npz(path, resolution, radius, center=None, scale=None):
    """An SDF file of a sphere of ``radius`` (cube units) at the cube's centre, optionally with a normalization."""
    sdf = sphere_sdf_grid(resolution, radius).astype(np.float32)
    extra = {} if center is None else {"center": np.asarray(center, dtype=np.float64), "scale": np.float64(scale)}
    np.savez(path, sdf=sdf, resolution=np.int64(resolution), **extra)
    return path


def run_json(capsys, *argv):
    assert main(["metrics", *map(str, argv), "--points", "20000", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_meshes_table_lists_every_metric(tmp_path, capsys):
    pred, gt = write_sphere(tmp_path / "pred.obj", 0.5), write_sphere(tmp_path / "gt.ply", 0.6)
    assert main(["metrics", str(pred), str(gt), "--points", "20000"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(METRIC_NAMES)
    iou_line = next(line for line in lines if line.startswith("iou"))
    assert " - " in iou_line and "-r RES" in iou_line
    # Values are right-aligned in one column: they all end at the same position.
    ends = set()
    for line in lines:
        name, value, _ = line.split(None, 2)
        ends.add(line.index(value, len(name)) + len(value))
    assert len(ends) == 1


def test_meshes_are_compared_in_the_ground_truths_frame(tmp_path, capsys):
    # Both spheres far from the origin and large: only a common normalization makes them concentric in the cube.
    pred = write_sphere(tmp_path / "pred.obj", 5.0, center=(10, 20, 30))
    gt = write_sphere(tmp_path / "gt.obj", 6.0, center=(10, 20, 30))
    m = run_json(capsys, pred, gt, "--partial", gt)  # the GT as "partial input": it lies one gap off
    assert set(m) == set(METRIC_NAMES)
    gap_over_diagonal = 1.0 / (12 * math.sqrt(3))  # scale-free: (6 - 5) / (2 * 6 * sqrt(3))
    assert m["cd"] == pytest.approx(1000 * 2 * gap_over_diagonal**2, rel=0.03)
    assert m["f1"] == 0.0 and m["iou"] is None
    assert m["uhd"] == pytest.approx(gap_over_diagonal, rel=0.1)


def test_resolution_voxelizes_meshes_for_iou(tmp_path, capsys):
    pred, gt = write_sphere(tmp_path / "pred.obj", 0.4), write_sphere(tmp_path / "gt.obj", 0.6)
    m = run_json(capsys, pred, gt, "-r", 32)
    assert m["iou"] == pytest.approx((0.4 / 0.6) ** 3, abs=0.03)


def test_sdf_files_give_iou_and_surface_metrics(tmp_path, capsys):
    pred = write_sphere_npz(tmp_path / "pred.npz", 32, 0.4)
    gt = write_sphere_npz(tmp_path / "gt.npz", 32, 0.6)
    m = run_json(capsys, pred, gt)
    assert m["iou"] == pytest.approx((0.4 / 0.6) ** 3, abs=0.03)
    assert m["hd"] == pytest.approx(0.2 / (1.2 * math.sqrt(3)), rel=0.1)


def test_mesh_against_sdf_file_uses_its_stored_normalization(tmp_path, capsys):
    # x_cube = (x - center) * scale: a cube-radius 0.6 sphere is a radius 1.2 sphere around (1, 2, 3) in the mesh.
    gt = write_sphere_npz(tmp_path / "gt.npz", 32, 0.6, center=(1.0, 2.0, 3.0), scale=0.5)
    pred = write_sphere(tmp_path / "pred.obj", 1.2, center=(1.0, 2.0, 3.0))
    m = run_json(capsys, pred, gt)
    assert m["f1"] > 0.99 and m["nc"] > 0.95 and m["cd"] < 0.1


@pytest.mark.parametrize(
    "argv_tail, fragment",
    [
        (["--points", "0"], "points"),
        (["-r", "0"], "resolution"),
    ],
)
def test_bad_options_give_one_line(tmp_path, capsys, argv_tail, fragment):
    pred, gt = write_sphere(tmp_path / "pred.obj", 0.5), write_sphere(tmp_path / "gt.obj", 0.6)
    assert main(["metrics", str(pred), str(gt), *argv_tail]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("poclab: error:") and fragment in err and len(err.splitlines()) == 1


def test_missing_file_gives_one_line(tmp_path, capsys):
    gt = write_sphere(tmp_path / "gt.obj", 0.6)
    assert main(["metrics", str(tmp_path / "nope.obj"), str(gt)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("poclab: error:") and "nope.obj" in err and len(err.splitlines()) == 1


def test_grids_of_different_resolutions_give_one_line(tmp_path, capsys):
    pred = write_sphere_npz(tmp_path / "pred.npz", 16, 0.4)
    gt = write_sphere_npz(tmp_path / "gt.npz", 32, 0.6)
    assert main(["metrics", str(pred), str(gt), "--points", "2000"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("poclab: error:") and "same shape" in err and len(err.splitlines()) == 1


def test_prediction_without_surface_scores_worst(tmp_path, capsys):
    pred = tmp_path / "empty.npz"
    np.savez(pred, sdf=np.ones((16, 16, 16), dtype=np.float32), resolution=np.int64(16))
    m = run_json(capsys, pred, write_sphere(tmp_path / "gt.obj", 0.6))
    assert (m["f1"], m["cmp"], m["in"]) == (0.0, 0.0, 100.0)
    assert m["cd"] is None and m["hd"] is None  # infinite distances print as null in strict JSON


def test_a_ground_truth_without_surface_is_named(tmp_path, capsys):
    gt = tmp_path / "flat.npz"
    np.savez(gt, sdf=np.ones((16, 16, 16), dtype=np.float32), resolution=np.int64(16))
    assert main(["metrics", str(write_sphere(tmp_path / "pred.obj", 0.6)), str(gt)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"poclab: error: {gt}: the SDF never crosses"), lines


def test_a_prediction_in_cube_coordinates_against_a_world_ground_truth_gets_a_hint(tmp_path, capsys):
    gt = write_sphere(tmp_path / "gt.obj", 5.0, center=(20.0, 0.0, 0.0))  # world coordinates: a scan, say
    in_cube = write_sphere(tmp_path / "completion.obj", 0.9)  # what `poclab complete` writes without --world
    in_world = write_sphere(tmp_path / "world.obj", 4.5, center=(20.0, 0.0, 0.0))
    assert main(["metrics", str(in_cube), str(gt), "--points", "5000", "--json"]) == 0
    err = capsys.readouterr().err
    assert "fits" in err and "--pred-in-cube" in err and "--world" in err
    assert main(["metrics", str(in_world), str(gt), "--points", "5000", "--json"]) == 0
    assert "warning" not in capsys.readouterr().err
    # both already in cube coordinates (a GT that normalize_mesh leaves as it is): nothing to say either
    assert main(["metrics", str(in_cube), str(write_sphere(tmp_path / "gt_cube.obj", 0.95)), "--points", "5000"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_a_prediction_in_cube_coordinates_is_caught_when_the_world_overlaps_the_cube(tmp_path, capsys):
    # A ground truth in coordinates of its own that overlap the cube (a unit-size scan off centre), and the mesh
    # `poclab complete` writes for it without --world: the GT's normalized box, in cube coordinates.
    gt = write_sphere(tmp_path / "gt.obj", 0.5, center=(0.3, 0.1, 0.0))
    in_cube = write_sphere(tmp_path / "completion.obj", 0.95)  # normalize_mesh maps the GT to radius 0.95
    common = ["--points", "20000", "--json"]
    assert main(["metrics", str(in_cube), str(gt), *common]) == 0
    out = capsys.readouterr()
    assert "warning:" in out.err and "--pred-in-cube" in out.err and len(out.err.strip().splitlines()) == 1
    wrong = json.loads(out.out)
    assert main(["metrics", str(in_cube), str(gt), "--pred-in-cube", *common]) == 0
    out = capsys.readouterr()
    assert "warning" not in out.err
    right = json.loads(out.out)
    assert right["f1"] > 0.8 > 0.3 > wrong["f1"]  # the same sphere in the right frame (20k points: F1 ~0.9)
    # the same prediction moved back to the GT file's coordinates needs no flag, and scores the same
    world = write_sphere(tmp_path / "world.obj", 0.5, center=(0.3, 0.1, 0.0))
    assert main(["metrics", str(world), str(gt), *common]) == 0
    out = capsys.readouterr()
    assert "warning" not in out.err and json.loads(out.out)["f1"] == pytest.approx(right["f1"], abs=0.05)


def test_pred_in_cube_is_for_mesh_files(tmp_path, capsys):
    pred = write_sphere_npz(tmp_path / "pred.npz", 16, 0.4)
    assert main(["metrics", str(pred), str(write_sphere(tmp_path / "gt.obj", 0.6)), "--pred-in-cube"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--pred-in-cube is for mesh files" in err and len(err.splitlines()) == 1


def test_a_partial_input_without_surface_is_flagged(tmp_path, capsys):
    empty = tmp_path / "empty.npz"
    np.savez(empty, sdf=np.ones((16, 16, 16), dtype=np.float32), resolution=np.int64(16))
    gt = write_sphere(tmp_path / "gt.obj", 0.6)
    assert main(["metrics", str(gt), str(gt), "--partial", str(empty), "--points", "2000", "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["uhd"] == 0.0
    assert "has no surface, so UHD" in out.err and len(out.err.strip().splitlines()) == 1
