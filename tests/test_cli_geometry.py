"""The `poclab sdf`, `poclab mesh` and `poclab bench` commands: outputs, and one-line errors on bad input."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from poclab.cli import main
from poclab.geometry.mesh_io import load_mesh
from poclab.geometry.sdf import load_sdf_npz
from poclab.bench.sdf import format_report, run_sdf_benchmark


def test_sdf_then_mesh_round_trip(write_mesh, tmp_path, capsys):
    box = trimesh.creation.box(extents=(4.0, 2.0, 3.0))
    box.apply_translation([5.0, 1.0, -2.0])
    src = write_mesh(box, "box.stl")
    out = tmp_path / "box.npz"
    assert main(["sdf", str(src), "-r", "32", "-o", str(out)]) == 0
    summary = capsys.readouterr().out.strip()
    assert summary.startswith("box.stl: 12 faces -> 32^3 SDF (winding sign)") and " s -> " in summary
    with np.load(out) as data:
        assert data["sdf"].shape == (32, 32, 32) and data["sdf"].dtype == np.float32
        assert int(data["resolution"]) == 32 and str(data["sign"]) == "winding"
        np.testing.assert_allclose(data["center"], [5.0, 1.0, -2.0])
        assert float(data["scale"]) == pytest.approx(1.9 / 4.0)
    cube_obj, world_obj = tmp_path / "cube.obj", tmp_path / "world.obj"
    assert main(["mesh", str(out), "-o", str(cube_obj)]) == 0
    assert main(["mesh", str(out), "-o", str(world_obj), "--world"]) == 0
    assert "watertight: True" in capsys.readouterr().out
    assert np.abs(load_mesh(cube_obj).vertices).max() < 1.0
    world = load_mesh(world_obj)
    np.testing.assert_allclose(world.bounds, box.bounds, atol=4.0 / 32)  # within a voxel of the source box
    assert world.volume == pytest.approx(box.volume, rel=0.05)


def test_shell_sign_and_level(write_mesh, tmp_path, capsys):
    src = write_mesh(trimesh.creation.icosphere(subdivisions=2), "ball.off")
    out = tmp_path / "ball.npz"
    assert main(["sdf", str(src), "-r", "16", "--tile-size", "8", "--sign", "shell", "-o", str(out)]) == 0
    sdf, normalization = load_sdf_npz(out)
    assert sdf.shape == (16, 16, 16) and normalization is not None
    assert main(["mesh", str(out), "-o", str(tmp_path / "ball.ply"), "--level", "0.1"]) == 0
    capsys.readouterr()


def _error_line(capsys, argv) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("poclab: error: ")
    assert "Traceback" not in captured.err
    return lines[0]


@pytest.mark.parametrize(
    "name, text, expected",
    [
        ("empty.obj", "", "empty"),
        ("noise.ply", "not a ply\n", "not a readable"),
        ("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN"),
        ("cloud.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces|point cloud|empty"),
        ("flat.obj", "v 2 2 2\nv 2 2 2\nv 2 2 2\nf 1 2 3\n", "zero extent"),
        ("points.xyz", "0 0 0\n", "unknown mesh extension"),
    ],
)
def test_sdf_bad_meshes(tmp_path, capsys, name, text, expected):
    path = tmp_path / name
    path.write_text(text)
    line = _error_line(capsys, ["sdf", str(path), "-o", str(tmp_path / "out.npz")])
    assert re.search(expected, line)


def test_sdf_bad_arguments(write_mesh, tmp_path, capsys):
    src = write_mesh(trimesh.creation.box(), "box.obj")
    out = str(tmp_path / "out.npz")
    assert "no such file" in _error_line(capsys, ["sdf", str(tmp_path / "absent.obj"), "-o", out])
    assert "multiple of the tile size 16" in _error_line(capsys, ["sdf", str(src), "-r", "40", "-o", out])
    assert "positive multiple" in _error_line(capsys, ["sdf", str(src), "-r", "-16", "-o", out])
    assert ".npz" in _error_line(capsys, ["sdf", str(src), "-o", str(tmp_path / "out.txt")])
    assert not (tmp_path / "out.npz").exists()


def test_mesh_bad_inputs(tmp_path, capsys):
    assert "no such SDF file" in _error_line(capsys, ["mesh", str(tmp_path / "absent.npz"), "-o", "x.obj"])
    flat = tmp_path / "flat.npz"
    np.savez(flat, sdf=np.ones((8, 8, 8), dtype=np.float32))
    assert f"{flat}: the SDF never crosses" in _error_line(capsys, ["mesh", str(flat), "-o", str(tmp_path / "x.obj")])
    grid = tmp_path / "cube_only.npz"
    np.savez(grid, sdf=np.linspace(-1, 1, 512, dtype=np.float32).reshape(8, 8, 8))
    assert "--world" in _error_line(capsys, ["mesh", str(grid), "-o", str(tmp_path / "x.obj"), "--world"])
    assert "unknown mesh extension" in _error_line(capsys, ["mesh", str(grid), "-o", str(tmp_path / "x.vtk")])


def test_bad_mesh_via_subprocess_has_no_traceback(tmp_path):
    path = tmp_path / "nan.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    result = subprocess.run(
        [sys.executable, "-m", "poclab.cli", "sdf", str(path), "-o", str(tmp_path / "o.npz")],
        capture_output=True, text=True, check=False,
    )
    assert result.returncode == 2
    assert result.stderr.startswith("poclab: error: ") and "Traceback" not in result.stderr


@pytest.mark.slow  # a timing benchmark on the 40k-face bunny: its run time follows the machine's load
def test_sdf_benchmark_report_shape():
    report = run_sdf_benchmark(resolutions=(16,), repeats=1)
    assert report["faces"] > 40000
    row = report["resolutions"]["16"]
    assert row["total_s"] > 0 and row["distance_s"] > 0 and row["winding_everywhere_s"] > 0
    assert "16^3: total" in format_report(report)


def test_bench_rejects_bad_repeats(capsys):
    assert "--repeats" in _error_line(capsys, ["bench", "sdf", "--repeats", "0"])


def test_sdf_checks_the_output_before_the_work_and_warns_on_no_inside(write_mesh, tmp_path, capsys, monkeypatch):
    import poclab.cli.sdf_cmd as sdf_cmd

    src = write_mesh(trimesh.creation.box(), "box.obj")
    real = sdf_cmd.mesh_to_sdf
    monkeypatch.setattr(sdf_cmd, "mesh_to_sdf", lambda *a, **k: pytest.fail("computed before checking -o"))
    assert "create it first" in _error_line(capsys, ["sdf", str(src), "-o", str(tmp_path / "no" / "x.npz")])
    assert "--tile-size" in _error_line(capsys, ["sdf", str(src), "--tile-size", "0", "-o", str(tmp_path / "x.npz")])
    monkeypatch.setattr(sdf_cmd, "mesh_to_sdf", real)
    capsys.readouterr()
    flat = write_mesh(trimesh.creation.annulus(0.5, 1.0, 0.01), "flat.obj")  # 0.01 thick: no sample inside
    assert main(["sdf", str(flat), "-r", "16", "-o", str(tmp_path / "flat.npz")]) == 0
    assert "warning: no sample is inside" in capsys.readouterr().err
    assert main(["sdf", str(src), "-r", "16", "-o", str(tmp_path / "box.npz")]) == 0
    assert "warning" not in capsys.readouterr().err


def test_sdf_of_a_mesh_with_inverted_faces_is_the_meshs_sdf(write_mesh, tmp_path, capsys):
    box = trimesh.creation.box(extents=(1.2, 0.8, 1.0))
    inverted = box.copy()
    inverted.invert()  # closed, every face pointing inward (volume -0.96)
    assert main(["sdf", str(write_mesh(box, "box.obj")), "-r", "32", "-o", str(tmp_path / "box.npz")]) == 0
    assert main(["sdf", str(write_mesh(inverted, "inv.obj")), "-r", "32", "-o", str(tmp_path / "inv.npz")]) == 0
    out, err = capsys.readouterr()
    assert "warning" not in err and "0.0% inside" not in out
    np.testing.assert_array_equal(load_sdf_npz(tmp_path / "inv.npz")[0], load_sdf_npz(tmp_path / "box.npz")[0])


def test_negative_seed_and_out_of_memory_are_one_line(write_mesh, tmp_path, capsys, monkeypatch):
    src = write_mesh(trimesh.creation.box(), "box.obj")
    assert "--seed must be a non-negative" in _error_line(
        capsys, ["metrics", str(src), str(src), "--seed", "-1", "--points", "100"])
    import poclab.cli.sdf_cmd as sdf_cmd

    def no_memory(*args, **kwargs):
        raise MemoryError()

    monkeypatch.setattr(sdf_cmd, "mesh_to_sdf", no_memory)
    assert "out of memory" in _error_line(capsys, ["sdf", str(src), "-o", str(tmp_path / "x.npz")])


def test_written_files_follow_the_umask(write_mesh, tmp_path, monkeypatch):
    import poclab.atomic

    src = write_mesh(trimesh.creation.icosphere(), "ball.obj")
    monkeypatch.setattr(poclab.atomic, "_UMASK", 0o027)  # the umask read when poclab was imported
    assert main(["sdf", str(src), "-r", "16", "-o", str(tmp_path / "x.npz")]) == 0
    assert main(["mesh", str(tmp_path / "x.npz"), "-o", str(tmp_path / "x.ply")]) == 0
    for name in ("x.npz", "x.ply"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o640  # not mkstemp's private 0o600
    assert not list(tmp_path.glob(".*.tmp"))
