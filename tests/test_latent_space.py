"""Latent-space paths: interpolation, decoding, and the smoothness scores against slow references and analytic SDFs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from completion_helpers import small_completer, sphere_grid
from poclab.errors import PoclabError, ResolutionError, SDFError
from poclab.evaluate.latent_space import (
    blend_grids,
    clip_limit,
    crossing_tiles,
    surface_samples,
    decode_path,
    eikonal_error,
    gradient_norm,
    interpolate_tokens,
    path_fractions,
    path_smoothness,
    path_summary,
    roundtrip_error,
    shape_path_scores,
    surface_band,
)
from poclab.models.grid_codes import decode_grid

RESOLUTION = 32


@pytest.fixture(scope="module")
def pvae():
    return small_completer().pvae


@pytest.fixture(scope="module")
def two_codes(pvae):
    generator = torch.Generator().manual_seed(3)
    return tuple(torch.randn(64, pvae.config.token_dim, generator=generator) for _ in range(2))


def slow_gradient_norm(values: np.ndarray, h: float) -> np.ndarray:
    """Reference: |grad f| sample by sample, central differences inside and one-sided ones on the border."""
    n = values.shape[0]
    out = np.zeros_like(values, dtype=np.float64)
    for i in range(n):
        for j in range(n):
            for k in range(n):
                total = 0.0
                for axis in range(3):
                    index = [i, j, k]
                    c = index[axis]
                    lo, hi = max(c - 1, 0), min(c + 1, n - 1)
                    index[axis] = hi
                    upper = values[tuple(index)]
                    index[axis] = lo
                    lower = values[tuple(index)]
                    total += ((upper - lower) / ((hi - lo) * h)) ** 2
                out[i, j, k] = np.sqrt(total)
    return out


def test_interpolation_matches_the_pointwise_formula_and_keeps_both_ends_exactly(two_codes):
    start, end = two_codes
    path = interpolate_tokens(start, end, 5)
    assert path.shape == (5, *start.shape)
    assert torch.equal(path[0], start) and torch.equal(path[-1], end)
    for k, s in enumerate((0.0, 0.25, 0.5, 0.75, 1.0)):
        torch.testing.assert_close(path[k], (1 - s) * start + s * end)


def test_interpolation_rejects_mismatched_ends_and_too_short_paths(two_codes):
    start, end = two_codes
    with pytest.raises(ResolutionError, match="same shape"):
        interpolate_tokens(start, end[:10], 5)
    with pytest.raises(PoclabError, match="at least 2 points"):
        interpolate_tokens(start, end, 1)
    assert path_fractions(3).tolist() == [0.0, 0.5, 1.0]


def test_decoded_path_equals_decoding_each_point_on_its_own(pvae, two_codes):
    path = interpolate_tokens(*two_codes, 3)
    grids = decode_path(pvae, path, RESOLUTION)
    tiles = decode_path(pvae, path)
    assert grids.shape == (3, RESOLUTION, RESOLUTION, RESOLUTION) and tiles.shape == (3, 64, 8, 8, 8)
    for k in range(3):
        np.testing.assert_allclose(grids[k], decode_grid(pvae, path[k], RESOLUTION), atol=1e-6)
        np.testing.assert_allclose(tiles[k], pvae.decode_tokens(path[k]).numpy(), atol=1e-6)


def test_decode_path_rejects_tokens_that_do_not_fit(pvae, two_codes):
    with pytest.raises(ResolutionError, match=r"\[K, T, 32\]"):
        decode_path(pvae, two_codes[0])
    with pytest.raises(ResolutionError, match="64 tiles"):
        decode_path(pvae, interpolate_tokens(*two_codes, 2)[:, :10], RESOLUTION)


def test_gradient_norm_equals_the_slow_reference_on_a_random_field():
    values = np.random.default_rng(0).normal(size=(7, 7, 7))
    np.testing.assert_allclose(gradient_norm(values, 0.3), slow_gradient_norm(values, 0.3), rtol=1e-12)


def test_an_exact_sphere_sdf_has_almost_no_eikonal_error_and_a_scaled_one_has_its_scale():
    grid = sphere_grid(RESOLUTION, 0.5)
    h = 2.0 / RESOLUTION
    # Central differences of |x| - r are exact up to the curvature: error O(h^2 / r^2), well under 1%.
    assert eikonal_error(grid, h, band=2 * h) < 0.01
    assert eikonal_error(3.0 * grid, h, band=6 * h) == pytest.approx(2.0, abs=0.03)
    assert np.isnan(eikonal_error(grid + 5.0, h, band=2 * h))  # nothing near a surface
    with pytest.raises(SDFError, match="NaN"):
        eikonal_error(np.full((4, 4, 4), np.nan), h, 1.0)


def test_a_path_of_exact_sdfs_at_constant_speed_is_smooth_and_a_jump_is_not():
    h = 2.0 / RESOLUTION
    radii = np.linspace(0.3, 0.6, 7)
    growing = np.stack([sphere_grid(RESOLUTION, r) for r in radii])  # |x| - r: an exact SDF at every point
    report = path_smoothness(growing, h, band=2 * h)
    assert report.fractions.tolist() == pytest.approx(np.linspace(0, 1, 7).tolist())
    assert np.all(report.eikonal < 0.01) and report.inner_eikonal < 0.01
    np.testing.assert_allclose(report.step_changes, 0.05, rtol=1e-5)  # each step moves every sample by dr
    assert report.unevenness == pytest.approx(1.0, abs=1e-5)

    jump = np.stack([growing[0]] * 3 + [growing[-1]] * 4)  # stays, then jumps in one step, then stays
    assert path_smoothness(jump, h, band=2 * h).unevenness == pytest.approx(6.0)
    doubled = path_smoothness(2.0 * growing, h, band=4 * h)
    assert doubled.end_eikonal == pytest.approx(1.0, abs=0.02)


def test_path_smoothness_needs_a_path_of_grids():
    with pytest.raises(ResolutionError, match="K >= 2"):
        path_smoothness(np.zeros((1, 4, 4, 4)), 0.5, 1.0)


def test_roundtrip_error_equals_decode_encode_decode_by_hand(pvae, two_codes):
    path = interpolate_tokens(*two_codes, 3)
    errors = roundtrip_error(pvae, path)
    assert errors.shape == (3,)
    for k in range(3):
        decoded = pvae.decode_tokens(path[k])
        again = pvae.decode_tokens(pvae.encode_tiles(decoded))
        expected = (again - pvae.clip(decoded)).abs().mean().item()
        assert errors[k] == pytest.approx(expected, rel=1e-5)
    np.testing.assert_array_equal(errors, roundtrip_error(pvae, path))  # deterministic


def test_surface_band_is_half_the_clamp_in_either_unit(pvae):
    config = pvae.config  # clamp 0.5, tile 8
    assert clip_limit(config) == pytest.approx(0.5)
    assert clip_limit(config, RESOLUTION) == pytest.approx(0.5 * 2 * 8 / RESOLUTION)
    assert surface_band(config) == pytest.approx(0.25)
    assert surface_band(config, RESOLUTION) == pytest.approx(0.25 * 2 * 8 / RESOLUTION)


def test_blending_two_spheres_is_the_pointwise_blend_and_clips_to_the_limit():
    small, large = sphere_grid(RESOLUTION, 0.3), sphere_grid(RESOLUTION, 0.6)
    blends = blend_grids(small, large, 3)
    np.testing.assert_array_equal(blends[0], small)
    np.testing.assert_allclose(blends[1], sphere_grid(RESOLUTION, 0.45), atol=1e-6)  # concentric: blend of radii
    clipped = blend_grids(small, large, 3, limit=0.1)
    assert clipped.max() == pytest.approx(0.1) and clipped.min() == pytest.approx(-0.1)
    with pytest.raises(ResolutionError, match="same shape"):
        blend_grids(small, large[:4], 3)


def test_path_summary_reads_the_ends_and_the_inner_points():
    report = path_smoothness(np.stack([sphere_grid(16, r) for r in (0.3, 0.4, 0.5, 0.6)]), 2 / 16, 0.25)
    row = path_summary(report, np.array([1.0, 3.0, 5.0, 2.0]))
    assert row["round trip ends"] == pytest.approx(1.5) and row["round trip between"] == pytest.approx(4.0)
    assert row["eikonal ends"] == pytest.approx(np.mean(report.eikonal[[0, 3]]))
    assert row["eikonal between"] == pytest.approx(np.mean(report.eikonal[1:3]))
    assert row["unevenness"] == pytest.approx(report.unevenness)
    assert path_summary(report)["round trip ends"] is None


def test_crossing_tiles_and_surface_samples_tell_surface_tiles_from_empty_ones():
    tiles = np.stack([np.full((2, 2, 2), 1.0), np.full((2, 2, 2), -1.0), np.array([-1.0, 1.0] * 4).reshape(2, 2, 2)])
    assert crossing_tiles(tiles).tolist() == [False, False, True]
    assert surface_samples(tiles, 1.5).tolist() == [8, 8, 8]
    assert surface_samples(np.stack([tiles[0], tiles[1], 0.1 * tiles[2]]), 0.5).tolist() == [0, 0, 8]


def test_scores_of_a_path_whose_inner_points_have_no_surface_are_nan_without_a_warning():
    h = 2.0 / 16
    path = np.stack([sphere_grid(16, 0.5), sphere_grid(16, 0.5) + 9.0, sphere_grid(16, 0.5)])
    report = path_smoothness(path, h, band=2 * h)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.isnan(report.inner_eikonal) and report.end_eikonal < 0.05


def test_shape_path_scores_are_the_steps_done_by_hand(pvae):
    from poclab.complete.refine import shape_tiles

    start, end = sphere_grid(RESOLUTION, 0.4), sphere_grid(RESOLUTION, 0.6, (0.1, 0.0, 0.0))
    row = shape_path_scores(pvae, start, end, count=5)
    codes = [pvae.encode_tiles(shape_tiles(pvae, g, RESOLUTION)) for g in (start, end)]
    path = interpolate_tokens(codes[0], codes[1], 5)
    scores = path_smoothness(decode_path(pvae, path, RESOLUTION), 2.0 / RESOLUTION, surface_band(pvae.config, RESOLUTION))
    expected = path_summary(scores, roundtrip_error(pvae, path))
    for key, value in expected.items():
        assert row[key] == pytest.approx(value, nan_ok=True)
    assert row["eikonal added"] == pytest.approx(scores.inner_eikonal - scores.end_eikonal, nan_ok=True)
    # without the round trip: the same path scores, and no round-trip entries
    quick = shape_path_scores(pvae, start, end, count=5, roundtrip=False)
    assert quick["round trip ends"] is None and quick["round trip between"] is None
    for key in ("eikonal ends", "eikonal between", "unevenness", "eikonal added"):
        assert quick[key] == pytest.approx(row[key], nan_ok=True)
    # the decodings passed to roundtrip_error are the ones it would make itself
    np.testing.assert_array_equal(roundtrip_error(pvae, path, decoded=decode_path(pvae, path)),
                                  roundtrip_error(pvae, path))
