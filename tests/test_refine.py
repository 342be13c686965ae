"""AutoDecoder refinement: it lowers the decoded error, batched equals tile by tile, seeded, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from completion_helpers import small_completer, sphere_grid
from poclab.cli import main
from poclab.errors import ResolutionError, SDFError
from poclab.geometry.sdf import load_sdf_npz, save_sdf_npz
from poclab.errors import ConfigError
from poclab.models.pvae import latents_from_tokens
from poclab.models.grid_codes import decode_grid
from poclab.complete.refine import reconstruction_metrics, refine_codes, shape_tiles

RESOLUTION = 32


@pytest.fixture(scope="module")
def completer():
    return small_completer()


@pytest.fixture(scope="module")
def decodable_tiles(completer):
    """Tiles the decoder can reproduce exactly: the decoding of random codes (an untrained encoder misses them)."""
    codes = torch.randn(64, completer.config.vae.token_dim, generator=torch.Generator().manual_seed(1))
    return completer.pvae.decode_tokens(codes)


def slow_tile_by_tile(pvae, tiles, start_tokens, steps, lr):
    """Reference: refine each tile's code alone, with its own Adam, from the same start."""
    pvae.eval()
    target = pvae.clip(tiles[:, None])
    out = []
    for t in range(len(tiles)):
        code = latents_from_tokens(start_tokens[t : t + 1].clone(), pvae.config.latent_channels).requires_grad_(True)
        optimizer = torch.optim.Adam([code], lr=lr)
        for _ in range(steps):
            optimizer.zero_grad()
            (pvae.decode(code) - target[t : t + 1]).abs().mean().backward()
            optimizer.step()
        out.append(code.detach().flatten(start_dim=1))
    pvae.zero_grad(set_to_none=True)
    return torch.cat(out)


@pytest.mark.slow  # 60 Adam steps through the decoder on 64 tiles
def test_refinement_lowers_the_error_of_decodable_tiles_by_a_clear_factor(completer, decodable_tiles):
    result = refine_codes(completer.pvae, decodable_tiles, steps=60, lr=0.1, seed=0)
    assert result.encoder_error > 10 * result.refined_error
    errors = result.history.errors
    assert errors.shape == (61,) and errors[0] == pytest.approx(result.encoder_error, rel=0.05)  # noise 1e-2
    assert np.mean(np.diff(errors) <= 0) > 0.9 and errors[-1] == errors.min()  # monotone-ish
    # every tile improves, not only the mean
    assert (result.history.tile_errors[-1] < result.encoder_tile_errors).all()


def test_refinement_improves_an_analytic_sphere_and_its_grid(completer):
    sdf = sphere_grid(RESOLUTION, 0.6)
    result = refine_codes(completer.pvae, sdf, steps=15, lr=0.05, resolution=RESOLUTION)
    assert result.refined_error < 0.95 * result.encoder_error
    # the recorded error is the error of the grid decoded from the final codes, recomputed from scratch
    decoded = decode_grid(completer.pvae, result.codes, RESOLUTION)
    target = completer.pvae.clip(shape_tiles(completer.pvae, sdf, RESOLUTION))
    from_grid = (shape_tiles(completer.pvae, decoded, RESOLUTION) - target).abs().mean()
    assert float(from_grid) == pytest.approx(result.refined_error, rel=1e-4, abs=1e-6)


def test_batched_refinement_equals_the_tile_by_tile_reference(completer, decodable_tiles):
    tiles = decodable_tiles[:6]
    result = refine_codes(completer.pvae, tiles, steps=3, lr=0.05, noise=0.0)
    assert torch.equal(result.history.codes[0], result.encoder_codes)  # no noise: the start is the mean
    reference = slow_tile_by_tile(completer.pvae, tiles, result.encoder_codes, steps=3, lr=0.05)
    torch.testing.assert_close(result.codes, reference, rtol=1e-4, atol=1e-5)
    assert not torch.equal(result.codes, result.encoder_codes)


def test_same_seed_same_codes_bit_for_bit_and_weights_untouched(completer, decodable_tiles):
    before = {k: v.clone() for k, v in completer.pvae.state_dict().items()}
    a = refine_codes(completer.pvae, decodable_tiles[:8], steps=4, lr=0.05, seed=3)
    b = refine_codes(completer.pvae, decodable_tiles[:8], steps=4, lr=0.05, seed=3)
    c = refine_codes(completer.pvae, decodable_tiles[:8], steps=4, lr=0.05, seed=4)
    assert torch.equal(a.codes, b.codes) and np.array_equal(a.history.tile_errors, b.history.tile_errors)
    assert not torch.equal(a.codes, c.codes)
    after = completer.pvae.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert all(p.grad is None and p.requires_grad for p in completer.pvae.parameters())


def test_history_records_every_kth_step_and_scrubs(completer, decodable_tiles):
    result = refine_codes(completer.pvae, decodable_tiles[:4], steps=7, lr=0.05, record_every=3)
    history = result.history
    assert history.steps.tolist() == [0, 3, 6, 7] and history.codes.shape == (4, 4, completer.config.vae.token_dim)
    assert history.tile_errors.shape == (8, 4)
    assert torch.equal(history.codes_at(5), history.codes[1]) and torch.equal(history.codes_at(7), result.codes)
    assert set(result.timings) == {"encode", "refine", "per_step"} and result.timings["refine"] > 0


def test_reconstruction_metrics_before_and_after(completer):
    sdf = sphere_grid(RESOLUTION, 0.6)
    result = refine_codes(completer.pvae, sdf, steps=2, lr=0.05, resolution=RESOLUTION)
    report = reconstruction_metrics(completer.pvae, sdf, result, RESOLUTION, points=200)
    assert set(report) == {"encoder", "refined"}
    assert set(report["refined"]) == {"iou", "f1", "cd", "hd", "l1"}
    assert report["refined"]["l1"] == result.refined_error and 0.0 <= report["encoder"]["iou"] <= 1.0


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(steps=0), ConfigError, "positive number of steps"),
        (dict(steps=-3), ConfigError, "positive number of steps"),
        (dict(lr=0.0), ConfigError, "learning rate"),
        (dict(noise=-1.0), ConfigError, "standard deviation"),
    ],
)
def test_bad_settings_are_one_line_errors(completer, kwargs, error, message):
    with pytest.raises(error, match=message):
        refine_codes(completer.pvae, sphere_grid(RESOLUTION, 0.5), resolution=RESOLUTION, **kwargs)


def test_bad_settings_name_the_callers_flags():
    from dataclasses import asdict

    from poclab.complete.refine import RefineSettings

    with pytest.raises(ConfigError, match=r"got 0; e\.g\. --steps 200$"):  # poclab refine's flags by default
        RefineSettings(steps=0)
    with pytest.raises(ConfigError, match=r"got 0; e\.g\. --refine-steps 200$"):  # poclab train slt's
        RefineSettings(steps=0, flag_prefix="--refine-")
    with pytest.raises(ConfigError, match=r"e\.g\. --refine-lr "):
        RefineSettings(lr=-1.0, flag_prefix="--refine-")
    # the wording is no setting: recorded settings and cache keys do not change with it
    assert asdict(RefineSettings(3, flag_prefix="--refine-")) == asdict(RefineSettings(3))
    assert RefineSettings(3, flag_prefix="--refine-") == RefineSettings(3)


def test_bad_grids_are_one_line_errors(completer):
    nan = sphere_grid(RESOLUTION, 0.5)
    nan[3, 4, 5] = np.nan
    with pytest.raises(SDFError, match="NaN"):
        refine_codes(completer.pvae, nan, steps=1, resolution=RESOLUTION)
    with pytest.raises(ResolutionError, match="32"):
        refine_codes(completer.pvae, sphere_grid(24, 0.5), steps=1, resolution=RESOLUTION)
    with pytest.raises(ResolutionError, match="resolution"):
        refine_codes(completer.pvae, sphere_grid(RESOLUTION, 0.5), steps=1)
    with pytest.raises(ResolutionError, match=r"\[T, 8, 8, 8\]"):
        refine_codes(completer.pvae, np.zeros((4, 16, 16, 16), np.float32), steps=1)
    nan_tiles = np.zeros((2, 8, 8, 8), np.float32)
    nan_tiles[1, 0, 0, 0] = np.inf
    with pytest.raises(SDFError):
        refine_codes(completer.pvae, nan_tiles, steps=1)


def test_cli_refine_writes_the_refined_sdf_and_reports(tmp_path, capsys):
    from completion_helpers import save_small_models

    pvae, _ = save_small_models(tmp_path)
    source = save_sdf_npz(tmp_path / "ball.npz", sphere_grid(RESOLUTION, 0.55))
    out = tmp_path / "refined.npz"
    assert main(["refine", str(source), "--vae", str(pvae), "--steps", "3", "--lr", "0.05", "--points", "200",
                 "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "encoder" in printed and "refined" in printed and "per step" in printed
    grid, _ = load_sdf_npz(out)
    assert grid.shape == (RESOLUTION,) * 3 and np.isfinite(grid).all()

    assert main(["refine", str(source), "--vae", str(pvae), "--steps", "0", "-o", str(out)]) == 2
    assert main(["refine", str(tmp_path / "missing.npz"), "--vae", str(pvae), "-o", str(out)]) == 2
    save_sdf_npz(tmp_path / "big.npz", sphere_grid(48, 0.55))
    assert main(["refine", str(tmp_path / "big.npz"), "--vae", str(pvae), "-o", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("poclab: error: ") for line in lines)
    assert "steps" in lines[0] and "no such SDF file" in lines[1] and "32^3" in lines[2]
