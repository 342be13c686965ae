"""Completion: the Completer against a slow tile-by-tile reference, determinism, masks, inputs and checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from completion_helpers import save_small_models, small_completer, sphere_grid, with_surface
from poclab.cli import main
from poclab.errors import CheckpointError, MaskError, ResolutionError
from poclab.geometry.sdf import save_sdf_npz
from poclab.models.checkpoint import save_checkpoint
from poclab.models.masks import TASKS, task_mask
from poclab.complete.completer import KEEP_GIVEN, NOTHING_GIVEN_WARNING, UNCONDITIONAL_WARNING, Completer
from poclab.complete.shape_input import FAR_OUTSIDE, load_shape_grid, partial_mesh, partial_sdf, surface_mesh
from poclab.cli.complete_cmd import KEEP_GIVEN as CLI_KEEP_GIVEN, TASK_NAMES


def reference_completion(completer: Completer, sdf: np.ndarray, mask: np.ndarray, keep: str = "predicted") -> np.ndarray:
    """The obvious slow path: loop over tiles by (i, j, k), one model call per tile; ``keep`` as KEEP_GIVEN."""
    cfg = completer.config
    p, t, side = cfg.tile_size, cfg.tiles_per_axis, cfg.tile_side
    tokens = torch.zeros(t**3, cfg.vae.token_dim)
    with torch.no_grad():
        for token, (i, j, k) in enumerate(np.ndindex(t, t, t)):
            if not mask[token]:
                tile = sdf[i * p:(i + 1) * p, j * p:(j + 1) * p, k * p:(k + 1) * p] / side
                tokens[token] = completer.pvae.encode(torch.from_numpy(tile.copy())[None, None]).mode().flatten()
        predicted = completer.slt(tokens[None], torch.from_numpy(mask)[None])[0]
        out = np.zeros_like(sdf)
        for token, (i, j, k) in enumerate(np.ndindex(t, t, t)):
            box = np.s_[i * p:(i + 1) * p, j * p:(j + 1) * p, k * p:(k + 1) * p]
            if keep == "sdf" and not mask[token]:
                out[box] = sdf[box]
                continue
            code = tokens[token] if keep == "latents" and not mask[token] else predicted[token]
            out[box] = completer.pvae.decode(code.reshape(1, cfg.vae.latent_channels, 2, 2, 2))[0, 0].numpy() * side
    return out


@pytest.fixture(scope="module")
def completer():
    return small_completer()


@pytest.fixture(scope="module")
def sphere():
    return sphere_grid(32, 0.6, center=(0.05, -0.1, 0.0))


@pytest.mark.parametrize("keep", KEEP_GIVEN)
def test_completion_matches_tile_by_tile_reference(keep, sphere):
    completer = small_completer()
    completer.keep_given = keep
    mask = task_mask("Half", 4)
    result = completer.complete(sphere, mask)
    np.testing.assert_allclose(result.sdf, reference_completion(completer, sphere, mask, keep), atol=1e-5)
    assert result.given == tuple(np.flatnonzero(~mask))
    assert set(result.timings) == {"encode", "slt", "decode", "marching_cubes", "total"}


def test_unknown_tiles_are_not_read(completer, sphere):
    mask = task_mask("Oct", 4)
    scrambled = sphere.copy()
    scrambled[partial_sdf(sphere, mask, 8) == FAR_OUTSIDE] = 0.123  # change only the unknown tiles
    assert np.array_equal(completer.complete(sphere, mask).sdf, completer.complete(scrambled, mask).sdf)


def test_same_seed_same_output_bit_for_bit(tmp_path, sphere):
    paths = save_small_models(tmp_path)
    first = Completer.from_checkpoints(*paths).complete_task(sphere, "r50", seed=3)
    second = Completer.from_checkpoints(*paths).complete_task(sphere, "r50", seed=3)
    other = Completer.from_checkpoints(*paths).complete_task(sphere, "r50", seed=4)
    assert np.array_equal(first.sdf, second.sdf) and first.given == second.given
    assert first.given != other.given


def test_no_given_tile_is_unconditional_generation(completer, sphere):
    result = completer.complete(sphere, np.ones(64, bool))
    assert result.given == () and UNCONDITIONAL_WARNING in result.warnings
    assert result.sdf.shape == (32, 32, 32) and np.isfinite(result.sdf).all()
    assert UNCONDITIONAL_WARNING not in completer.complete(sphere, task_mask("Half", 4)).warnings


def test_given_tiles_without_any_of_the_shape_are_flagged(completer):
    # a small sphere in the top back left corner; Oct gives the bottom right front octant, which holds none of it
    corner = sphere_grid(32, 0.2, (-0.6, 0.6, -0.6))
    oct_mask = task_mask("Oct", 4)
    result = completer.complete(corner, oct_mask)
    assert NOTHING_GIVEN_WARNING in result.warnings and UNCONDITIONAL_WARNING not in result.warnings
    # the same mask on a sphere that reaches into the given octant, and a mask that gives the corner: no flag
    assert NOTHING_GIVEN_WARNING not in completer.complete(sphere_grid(32, 0.5), oct_mask).warnings
    assert NOTHING_GIVEN_WARNING not in completer.complete(corner, ~oct_mask).warnings


def test_bad_grid_and_mask_raise(completer, sphere):
    with pytest.raises(ResolutionError, match="32\\^3"):
        completer.complete(sphere_grid(16, 0.5), task_mask("Half", 4))
    with pytest.raises(MaskError, match="64 boolean"):
        completer.complete(sphere, np.ones(8, bool))
    half = task_mask("Half", 4)
    with pytest.raises(MaskError, match=r"shaped \(64,\) or \(4, 4, 4\).*got shape \(8, 8\)"):
        completer.complete(sphere, half.reshape(8, 8))  # 64 entries, but no tile grid
    with pytest.raises(MaskError, match="with values other than 0 and 1"):
        completer.complete(sphere, np.arange(64))
    with pytest.raises(MaskError, match=r"of float64; pass a bool or 0/1 integer array"):
        completer.complete(sphere, half.astype(float))  # the values are 0 and 1: the dtype is what is refused
    as_ints = completer.complete(sphere, half.astype(np.int64)).sdf  # 0/1 integers and (T, T, T) are masks
    assert np.array_equal(as_ints, completer.complete(sphere, half.reshape(4, 4, 4)).sdf)
    with pytest.raises(MaskError, match="64 boolean"):
        completer.encode_grid(sphere, np.ones(3, bool))
    with pytest.raises(MaskError, match="the mask seed of R25 must be an integer >= 0, got -1"):
        completer.complete_task(sphere, "r25", seed=-1)
    assert np.array_equal(task_mask("Half", 4, seed=-1), half)  # a task that draws nothing ignores its seed


def test_partial_sdf_and_mesh_keep_only_given_tiles(sphere):
    mask = task_mask("Half", 4)  # given: low y
    part = partial_sdf(sphere, mask, 8)
    assert np.array_equal(part[:, :16], sphere[:, :16]) and np.all(part[:, 16:] == FAR_OUTSIDE)
    full = surface_mesh(sphere)
    kept = partial_mesh(full, mask, 4)
    assert 0 < len(kept.faces) < len(full.faces)
    assert kept.triangles_center[:, 1].max() <= 0.0 + 1e-9  # low-y tiles end at y = 0
    # every face of the full mesh with its centroid below y = 0 is kept
    assert len(kept.faces) == int((full.triangles_center[:, 1] < 0).sum())


def test_load_shape_grid_from_npz_and_mesh(tmp_path, sphere):
    save_sdf_npz(tmp_path / "s.npz", sphere)
    assert np.array_equal(load_shape_grid(tmp_path / "s.npz", 32).sdf, sphere)
    with pytest.raises(ResolutionError, match="-r 64"):
        load_shape_grid(tmp_path / "s.npz", 64)
    trimesh.creation.icosphere(subdivisions=3, radius=1.0).export(tmp_path / "ball.obj")
    grid = load_shape_grid(tmp_path / "ball.obj", 32)
    assert grid.sdf.shape == (32, 32, 32) and grid.normalization is not None
    assert grid.sdf[16, 16, 16] < -0.8 and grid.sdf[0, 0, 0] > 0  # normalized to radius 0.95


def test_checkpoint_problems_are_checkpoint_errors(tmp_path):
    pvae, slt = save_small_models(tmp_path)
    with pytest.raises(CheckpointError, match="does not exist"):
        Completer.from_checkpoints(tmp_path / "missing.pt", slt)
    (tmp_path / "cut.pt").write_bytes(slt.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="truncated"):
        Completer.from_checkpoints(pvae, tmp_path / "cut.pt")
    torch.save({"weights": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a poclab checkpoint"):
        Completer.from_checkpoints(pvae, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="pvae checkpoint"):
        Completer.from_checkpoints(pvae, pvae)
    other = small_completer()
    save_checkpoint(tmp_path / "other.pt", other.slt, other.config.__class__(
        name="tiny", resolution=32, tile_size=8, vae=other.config.vae, slt=other.config.slt), kind="slt")
    with pytest.raises(CheckpointError, match="preset"):
        Completer.from_checkpoints(pvae, tmp_path / "other.pt")


def test_cli_task_names_match_the_masks():
    assert TASK_NAMES == tuple(t.lower() for t in TASKS)
    assert CLI_KEEP_GIVEN == KEEP_GIVEN


def test_given_tiles_kept_exactly_and_unknown_ones_decoded(sphere):
    mask = task_mask("Half", 4)
    kept = small_completer()
    completed = kept.complete(sphere, mask).sdf
    predicted = small_completer()
    predicted.keep_given = "predicted"
    everywhere = predicted.complete(sphere, mask).sdf
    given = np.repeat(np.repeat(np.repeat(~mask.reshape(4, 4, 4), 8, 0), 8, 1), 8, 2)  # voxel mask of given tiles
    np.testing.assert_array_equal(completed[given], sphere[given])
    np.testing.assert_array_equal(completed[~given], everywhere[~given])
    assert not np.allclose(everywhere[given], sphere[given], atol=1e-2)  # so the first check could fail


def test_unknown_keep_given_is_a_clear_error():
    c = small_completer()
    with pytest.raises(MaskError, match="keep_given"):
        Completer(c.pvae, c.slt, c.config, keep_given="everything")


def test_cli_complete_writes_mesh_and_json(tmp_path, capsys, sphere):
    model = with_surface(small_completer(), sphere, task_mask("Half", 4))
    pvae = save_checkpoint(tmp_path / "pvae.pt", model.pvae, model.config, kind="pvae")
    slt = save_checkpoint(tmp_path / "slt.pt", model.slt, model.config, kind="slt")
    save_sdf_npz(tmp_path / "s.npz", sphere)
    out = tmp_path / "out.obj"
    code = main(["complete", str(tmp_path / "s.npz"), "--task", "Half", "-o", str(out), "--vae", str(pvae),
                 "--checkpoint", str(slt), "--points", "500", "--json"])
    assert code == 0 and out.is_file()
    text = capsys.readouterr().out
    report = json.loads(text)
    assert report["task"] == "half" and report["given_tiles"] == list(np.flatnonzero(~task_mask("Half", 4)))
    assert f'"given_tiles": {report["given_tiles"]}' in text  # the 32 tiles on one line, not 32 lines
    assert set(report["metrics"]) >= {"iou", "f1", "cd", "hd", "uhd"} and report["timings_ms"]["total"] > 0
    assert report["faces"] == len(trimesh.load(out).faces) > 0
    assert report["runtime"] == "torch"
    # the same command again (an R50 mask drawn from --seed): the same file to the byte, the same report but timings
    runs = []
    for name in ("a", "b"):
        assert main(["complete", str(tmp_path / "s.npz"), "--task", "r50", "--seed", "3", "-o",
                     str(tmp_path / f"{name}.obj"), "--vae", str(pvae), "--checkpoint", str(slt), "--points", "500",
                     "--json"]) == 0
        runs.append({k: v for k, v in json.loads(capsys.readouterr().out).items() if k not in ("timings_ms", "output")})
    assert (tmp_path / "a.obj").read_bytes() == (tmp_path / "b.obj").read_bytes()
    assert runs[0] == runs[1] and runs[0]["given_tiles"] != report["given_tiles"]


def test_cli_complete_on_onnx_runtime_same_mesh_and_clean_json(tmp_path, capsys, sphere, monkeypatch):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path / "cache"))
    model = with_surface(small_completer(), sphere, task_mask("Half", 4))
    pvae = save_checkpoint(tmp_path / "pvae.pt", model.pvae, model.config, kind="pvae")
    slt = save_checkpoint(tmp_path / "slt.pt", model.slt, model.config, kind="slt")
    save_sdf_npz(tmp_path / "s.npz", sphere)
    meshes = {}
    for runtime in ("torch", "onnx", "onnx-int8"):
        out = tmp_path / f"{runtime}.obj"
        assert main(["complete", str(tmp_path / "s.npz"), "--task", "half", "-o", str(out), "--vae", str(pvae),
                     "--checkpoint", str(slt), "--no-metrics", "--json", "--runtime", runtime]) == 0
        captured = capsys.readouterr()
        assert json.loads(captured.out)["runtime"] == runtime and captured.err == ""  # export, quantization: silent
        meshes[runtime] = trimesh.load(out)
    assert len(meshes["onnx"].faces) == len(meshes["torch"].faces)
    assert np.abs(meshes["onnx"].vertices - meshes["torch"].vertices).max() < 1e-4
    # 8-bit products: close, not the same. 99% of the vertices lie within a tenth of a voxel (2 / 32) of the float32
    # surface (a few of a small model's near-zero SDF values change sign and move a vertex by up to a voxel)
    near = trimesh.proximity.closest_point(meshes["torch"], meshes["onnx-int8"].vertices)[1]
    assert np.percentile(near, 99) < 0.1 * 2 / 32 and near.mean() < 0.02 * 2 / 32 and near.max() > 0


def test_cli_complete_empty_completion_is_one_line(tmp_path, capsys, sphere):
    pvae, slt = save_small_models(tmp_path)  # untrained: decodes to one sign, no surface
    save_sdf_npz(tmp_path / "s.npz", sphere)
    code = main(["complete", str(tmp_path / "s.npz"), "--task", "half", "-o", str(tmp_path / "o.obj"),
                 "--vae", str(pvae), "--checkpoint", str(slt), "--no-metrics", "--keep-given", "predicted"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "no surface" in err and "\n" not in err and not (tmp_path / "o.obj").exists()


def test_cli_complete_bad_checkpoint_is_one_line(tmp_path, capsys, sphere):
    save_sdf_npz(tmp_path / "s.npz", sphere)
    (tmp_path / "bad.pt").write_text("not a checkpoint")
    code = main(["complete", str(tmp_path / "s.npz"), "--task", "oct", "-o", str(tmp_path / "o.obj"),
                 "--vae", str(tmp_path / "bad.pt"), "--checkpoint", str(tmp_path / "bad.pt")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("poclab: error:") and "\n" not in err


def test_cli_complete_checks_the_output_path_before_the_work(tmp_path, capsys, sphere):
    save_sdf_npz(tmp_path / "s.npz", sphere)
    (tmp_path / "bad.pt").write_text("not a checkpoint")  # never read: the output path is checked first
    for out, expected in ((tmp_path / "o.vtk", "unknown mesh extension"), (tmp_path / "no" / "o.obj", "create it")):
        code = main(["complete", str(tmp_path / "s.npz"), "--task", "half", "-o", str(out),
                     "--vae", str(tmp_path / "bad.pt")])
        err = capsys.readouterr().err.strip()
        assert code == 2 and expected in err and "\n" not in err


def test_cli_complete_world_coordinates(tmp_path, capsys):
    ball = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    ball.apply_translation([10.0, 0.0, 0.0])
    ball.export(tmp_path / "ball.obj")
    grid = load_shape_grid(tmp_path / "ball.obj", 32)
    model = with_surface(small_completer(), grid.sdf, task_mask("Oct", 4))
    pvae = save_checkpoint(tmp_path / "pvae.pt", model.pvae, model.config, kind="pvae")
    slt = save_checkpoint(tmp_path / "slt.pt", model.slt, model.config, kind="slt")
    out = tmp_path / "world.obj"
    assert main(["complete", str(tmp_path / "ball.obj"), "--task", "oct", "-o", str(out), "--vae", str(pvae),
                 "--checkpoint", str(slt), "--no-metrics", "--world"]) == 0
    vertices = trimesh.load(out).vertices
    # the cube [-1, 1]^3 maps back to the ball's frame: centre (10, 0, 0), half side 3 / 0.95
    assert vertices[:, 0].min() >= 10 - 3.0 / 0.95 - 1e-6 and vertices[:, 0].max() <= 10 + 3.0 / 0.95 + 1e-6
    assert "oct" in capsys.readouterr().out


def test_cli_complete_refuses_before_the_work_what_it_cannot_do(tmp_path, capsys, sphere):
    pvae, slt = save_small_models(tmp_path)
    save_sdf_npz(tmp_path / "s.npz", sphere)  # no normalization stored
    np.savez(tmp_path / "empty.npz", sdf=np.ones_like(sphere))  # nothing inside: no ground truth to score
    trimesh.creation.annulus(0.5, 1.0, 0.01).export(tmp_path / "flat.obj")
    base = ["--task", "half", "-o", str(tmp_path / "o.obj"), "--vae", str(pvae), "--checkpoint", str(slt)]
    for argv, expected in (([str(tmp_path / "s.npz"), "--world"], "--world cannot apply"),
                           ([str(tmp_path / "empty.npz")], "no zero crossing"),
                           ([str(tmp_path / "flat.obj")], "try --sign shell, or --no-metrics"),
                           ([str(tmp_path / "s.npz"), "--checkpoint", str(tmp_path)], "is a directory")):
        code = main(["complete", argv[0], *base, *argv[1:]])  # a later --checkpoint overrides base's
        err = capsys.readouterr().err.strip()
        assert code == 2 and expected in err and "\n" not in err, (argv, err)
    assert not (tmp_path / "o.obj").exists()
