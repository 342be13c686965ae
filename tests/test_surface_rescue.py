"""Surface rescue (an experiment): the rule against a naive loop, the exemplars of analytic grids, its completer."""

from __future__ import annotations

import collections
import json
import types

import numpy as np
import pytest
import torch

from completion_helpers import small_completer, sphere_grid
from poclab.errors import ConfigError, DatasetError, ResolutionError
from poclab.geometry.grid import cell_centers
from poclab.geometry.tile_sampling import denormalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles
from poclab.models.masks import surface_tiles, task_mask
from poclab.evaluate.evaluation import mask_seed
from poclab.experiments.surface_rescue import RescueCompleter, SurfaceRescue


def _naive_rule(latents, has_surface, surface, empty, ratio):
    """One query at a time, distances by an explicit loop over the exemplars."""
    out, rescued = latents.clone(), []
    for m, q in enumerate(latents):
        d_s = [float(torch.sqrt(((q - b) ** 2).sum())) for b in surface]
        d_e = min(float(torch.sqrt(((q - b) ** 2).sum())) for b in empty)
        hit = not bool(has_surface[m]) and min(d_s) < ratio * d_e
        if hit:
            out[m] = surface[int(np.argmin(d_s))]
        rescued.append(hit)
    return out, torch.tensor(rescued)


@pytest.mark.parametrize("ratio", [0.8, 1.0, 1.5])
def test_rule_matches_a_naive_loop(ratio):
    g = torch.Generator().manual_seed(0)
    surface, empty = torch.randn(40, 6, generator=g), torch.randn(30, 6, generator=g) + 0.5
    latents = torch.randn(25, 6, generator=g)
    has_surface = torch.rand(25, generator=g) < 0.3
    result = SurfaceRescue(surface, empty, ratio).rescue(latents, has_surface)
    expected, rescued = _naive_rule(latents, has_surface, surface, empty, ratio)
    assert torch.equal(result.rescued, rescued)
    assert torch.allclose(result.latents, expected)
    assert 0 < int(rescued.sum()) < 25  # the case is not trivial either way


def test_distances_are_the_nearest_exemplars_of_each_kind():
    g = torch.Generator().manual_seed(1)
    surface, empty = torch.randn(20, 5, generator=g), torch.randn(15, 5, generator=g)
    latents = torch.randn(9, 5, generator=g)
    d_surface, nearest, d_empty = SurfaceRescue(surface, empty).distances(latents)
    to_surface = torch.cdist(latents.double(), surface.double())  # [9, 20], an independent route
    assert torch.allclose(d_surface.double(), to_surface.min(dim=1).values, atol=1e-5)
    assert torch.equal(nearest, to_surface.argmin(dim=1))
    assert torch.allclose(d_empty.double(), torch.cdist(latents.double(), empty.double()).min(dim=1).values,
                          atol=1e-5)


def test_tiles_with_surface_and_tiles_at_an_empty_exemplar_are_kept():
    surface, empty = torch.eye(4)[:2] * 3.0, torch.eye(4)[2:] * 3.0
    latents = torch.stack([surface[0], surface[1], empty[0], surface[0] * 0.5])
    has_surface = torch.tensor([True, False, False, False])
    result = SurfaceRescue(surface, empty, ratio=100.0).rescue(latents, has_surface)
    # row 0 decodes to surface: kept; row 1 sits on a surface exemplar; row 2 on an empty one (d_e = 0: never)
    assert result.rescued.tolist() == [False, True, False, True]
    assert torch.equal(result.latents[3], surface[0]) and torch.equal(result.latents[0], latents[0])


def test_ratio_leans_towards_surface():
    surface, empty = torch.tensor([[0.0, 0.0]]), torch.tensor([[4.0, 0.0]])
    query = torch.tensor([[2.5, 0.0]])  # d_s = 2.5, d_e = 1.5: nearer the empty exemplar
    no = torch.tensor([False])
    assert not SurfaceRescue(surface, empty, 1.0).rescue(query, no).rescued.item()
    assert not SurfaceRescue(surface, empty, 1.6).rescue(query, no).rescued.item()  # 2.5 < 2.4 is false
    assert SurfaceRescue(surface, empty, 1.7).rescue(query, no).rescued.item()  # 2.5 < 2.55


def test_exemplars_of_a_sphere_are_the_tiles_it_crosses():
    n, p, radius = 32, 8, 0.55
    sdf = sphere_grid(n, radius)
    tokens = np.random.default_rng(0).normal(size=(1, 64, 5)).astype(np.float32)
    rescue = SurfaceRescue.from_training_shapes(tokens, [sdf], p)
    # analytic: a tile holds surface when its samples' distances from the centre straddle the radius
    c = cell_centers(n)
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    r = grid_to_tiles(np.sqrt(x**2 + y**2 + z**2), p).reshape(64, -1)
    crosses = (r.min(1) <= radius) & (r.max(1) >= radius)
    assert 0 < crosses.sum() < 64
    assert torch.equal(rescue.surface, torch.from_numpy(tokens[0][crosses]))
    assert torch.equal(rescue.empty, torch.from_numpy(tokens[0][~crosses]))


def test_bad_settings_are_specific_errors():
    a = torch.zeros(3, 4)
    with pytest.raises(ConfigError, match="positive"):
        SurfaceRescue(a, a, ratio=0.0)
    with pytest.raises(DatasetError, match="with and without surface"):
        SurfaceRescue(a, torch.zeros(0, 4))
    with pytest.raises(ResolutionError, match="one D"):
        SurfaceRescue(a, torch.zeros(3, 5))
    with pytest.raises(ResolutionError, match="do not match"):
        SurfaceRescue.from_training_shapes(np.zeros((2, 64, 4)), [sphere_grid(32, 0.5)], 8)


def _bank_from(completer, sdf):
    """Exemplars of one sphere: its own encoded tiles, split by the tiles that hold surface."""
    tokens = completer.encode_grid(sdf).numpy()[None]
    return SurfaceRescue.from_training_shapes(tokens, [sdf], completer.config.tile_size)


def _some_tiles_empty(completer, sdf, mask):
    """Shift the decoder's output bias so that about half of the unknown tiles decode without a zero crossing."""
    tiles = grid_to_tiles(completer.complete(sdf, mask).sdf / completer.config.tile_side, 8)[mask]
    final = completer.pvae.decoder.layers[-1]
    with torch.no_grad():
        final.bias -= float(np.median(tiles.reshape(len(tiles), -1).min(1)))
    return completer


def test_completer_rescues_only_unknown_tiles_that_decode_empty():
    sdf, mask = sphere_grid(32, 0.5), task_mask("Half", 4)
    completer = _some_tiles_empty(small_completer(), sdf, mask)
    plain = completer.complete(sdf, mask)
    bank = _bank_from(completer, sdf)

    nothing = RescueCompleter(completer, bank.with_ratio(1e-9)).complete(sdf, mask)
    assert nothing.rescued == () and np.array_equal(nothing.sdf, plain.sdf)

    every = RescueCompleter(completer, bank.with_ratio(1e9)).complete(sdf, mask)
    decoded_empty = ~surface_tiles(grid_to_tiles(plain.sdf, 8))
    assert 0 < len(every.rescued) < mask.sum()
    assert set(every.rescued) == set(np.flatnonzero(mask & decoded_empty))  # given tiles are never candidates
    tiles, before = grid_to_tiles(every.sdf, 8), grid_to_tiles(plain.sdf, 8)
    exemplars = denormalize_grid_tiles(completer.pvae.decode_tokens(bank.surface).numpy(), 32)  # [Ms, p, p, p]
    for t in range(64):  # untouched tiles are bit for bit the plain completion's; rescued ones a surface exemplar's
        if t in every.rescued:
            assert min(np.abs(tiles[t] - e).max() for e in exemplars) < 1e-5
        else:
            assert np.array_equal(tiles[t], before[t])
    again = RescueCompleter(completer, bank.with_ratio(1e9)).complete(sdf, mask)
    assert np.array_equal(again.sdf, every.sdf) and again.rescued == every.rescued


def test_the_core_commands_have_no_rescue_flags(capsys):
    from poclab.cli import main

    for command in ("complete", "evaluate"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert "--rescue" not in capsys.readouterr().out


def test_diagnosis_sees_what_the_completer_does():
    from poclab.experiments.rescue_diagnosis import diagnose_rescue
    from poclab.experiments.rescue_plot import plot_rescue

    sdf, mask = sphere_grid(32, 0.5), task_mask("Half", 4)
    completer = _some_tiles_empty(small_completer(), sdf, mask)
    bank = _bank_from(completer, sdf).with_ratio(1.5)
    diagnosis = diagnose_rescue(completer, bank, sdf, mask)
    flat = np.asarray(mask).reshape(-1)
    assert diagnosis.tiles.tolist() == np.flatnonzero(flat).tolist()
    # the rule's verdict is the completer's
    assert tuple(diagnosis.tiles[diagnosis.rescued]) == RescueCompleter(completer, bank).complete(sdf, mask).rescued
    assert 0 < diagnosis.rescued.sum() and not (diagnosis.rescued & diagnosis.predicted_surface).any()
    # depths against the plain completion's decoded tiles and the analytic sphere, in voxels of 2/32
    voxel = 2.0 / 32
    plain = grid_to_tiles(completer.complete(sdf, mask).sdf, 8)[flat]
    assert np.allclose(diagnosis.predicted_min, plain.reshape(len(plain), -1).min(1) / voxel, atol=1e-4)
    truth = grid_to_tiles(sdf, 8)[flat]
    assert np.allclose(diagnosis.truth_min, truth.reshape(len(truth), -1).min(1) / voxel)
    assert diagnosis.truth_min.min() < -0.4 / voxel  # the sphere's centre tiles reach 0.5 - sqrt(3) * 0.125 deep
    assert np.array_equal(diagnosis.truth_surface, surface_tiles(truth))
    d_s, _, d_e = bank.distances(completer.predict_tokens(completer.encode_grid(sdf, which=~flat), flat)[flat])
    assert np.allclose(diagnosis.d_surface, d_s.numpy()) and np.allclose(diagnosis.d_empty, d_e.numpy())
    assert f"commits {int(diagnosis.rescued.sum())} tile(s)" in diagnosis.summary()
    figure = plot_rescue(diagnosis)
    assert len(figure.axes) == 2


def test_completion_gaps_says_what_the_rescued_tiles_hold():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "completion_gaps.py"
    spec = importlib.util.spec_from_file_location("completion_gaps", path)
    gaps = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gaps)

    sdf = sphere_grid(32, 0.5)
    completer = _some_tiles_empty(small_completer(), sdf, task_mask("Half", 4))
    rescuer = RescueCompleter(completer, _bank_from(completer, sdf).with_ratio(1e9))  # every empty-decoding tile
    records = [types.SimpleNamespace(id="s0", category="ball", sdf=sdf)]
    row, _ = gaps.task_gaps(rescuer, records, "half", points=500, seed=0)
    mask = np.asarray(task_mask("half", 4, mask_seed(0, 0))).reshape(-1)
    result = rescuer.complete(sdf, mask)
    truth = surface_tiles(grid_to_tiles(sdf, 8))
    empty = sum(not truth[k] for k in result.rescued)
    assert len(result.rescued) > 0
    assert row["rescued"].startswith(f"{len(result.rescued)} tiles rescued, {empty} of them without ground-truth")
    assert "rescued" not in gaps.task_gaps(completer, records, "half", points=500, seed=0)[0]
    inside = [(3, 30), (40, 50), (1, 20)]
    line = gaps.rescue_line(collections.Counter(rescued=4, rescued_empty=1), inside)
    assert "median 3 samples inside in the completion against 30" in line
    assert "(median ratio 0.10; under a tenth of the truth's in 33%)" in line  # 3/30 is not under a tenth


def test_diagnosis_of_a_mask_with_nothing_unknown_is_empty():
    from poclab.experiments.rescue_diagnosis import diagnose_rescue

    sdf = sphere_grid(32, 0.5)
    completer = small_completer()
    diagnosis = diagnose_rescue(completer, _bank_from(completer, sdf), sdf, np.zeros(64, bool))
    assert len(diagnosis.tiles) == 0 and not diagnosis.rescued.any()
    assert diagnosis.summary().startswith("0 unknown tiles")
