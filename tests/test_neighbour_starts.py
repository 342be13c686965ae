"""Neighbour starts: samples 1 to K - 1 of the flow sampler begin part-way along the path to a retrieved training
shape (``FlowSampler.sample(start=, start_time=)``, ``SampledCompleter(neighbours=)``, ``--neighbours``)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from poclab.cli import main as cli_main
from poclab.complete.completer import Completer
from poclab.complete.retrieval_index import RetrievalIndex
from poclab.complete.sampling import SampledCompleter, sample_seed
from poclab.complete.sampling_settings import SamplingSettings
from poclab.errors import ConfigError
from poclab.geometry.tiles import grid_to_tiles
from poclab.models.config import SLTConfig
from poclab.models.masks import task_mask
from poclab.models.sampler import FlowSampler, sample_noise
from conftest import sphere_sdf_grid


class StateEcho(FlowSampler):
    """A sampler whose prediction is its state: Euler steps then stay where the flow starts, so :meth:`sample`
    returns its start state x_t0 itself; it records the times it is called at."""

    def forward(self, tokens, mask, state, t):
        self.times.append(t.clone())
        return state


def echo_sampler() -> StateEcho:
    sampler = StateEcho(SLTConfig(token_dim=3, tiles_per_axis=2, width=16, heads=2, ff_dim=16, layers=1))
    sampler.noise_scale.fill_(2.0)
    sampler.times = []
    return sampler


def test_a_start_at_time_t0_is_the_point_of_the_straight_path_there_and_the_steps_cover_t0_to_1():
    sampler = echo_sampler()
    tokens, noise, start = (torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(i)) for i in range(3))
    mask = torch.zeros(2, 8, dtype=torch.bool)
    mask[:, 4:] = True
    t0 = torch.tensor([0.0, 0.25])
    out = sampler.sample(tokens, mask, noise, steps=4, temperature=0.5, start=start, start_time=t0)
    x0 = noise * 2.0 * 0.5
    expected = (1 - t0)[:, None, None] * x0 + t0[:, None, None] * start  # row 0: the noise alone
    torch.testing.assert_close(out[mask], expected[mask])
    assert torch.equal(out[~mask], tokens[~mask])  # the given tokens as given
    times = torch.stack(sampler.times)  # [steps, B]
    torch.testing.assert_close(times[:, 0], torch.tensor([0.0, 0.25, 0.5, 0.75]))
    torch.testing.assert_close(times[:, 1], torch.tensor([0.25, 0.4375, 0.625, 0.8125]))
    for bad in (1.0, -0.1):
        with pytest.raises(ConfigError, match=r"starts at a time in \[0, 1\)"):
            sampler.sample(tokens, mask, noise, start=start, start_time=bad)


def test_a_start_at_time_zero_is_a_draw_from_noise_bit_for_bit():
    shipped = SampledCompleter.from_checkpoints(settings=SamplingSettings(mean_time=0.0))  # all draws from noise
    given = torch.randn(64, shipped.config.slt.token_dim, generator=torch.Generator().manual_seed(0))
    mask = task_mask("oct", 4)
    seeds = [sample_seed(1, i) for i in range(3)]
    plain = shipped.sample_tokens(given, mask, seeds)
    k, (t, d) = 3, given.shape
    mask_t = torch.from_numpy(mask)[None].expand(k, t)
    started = shipped.sampler.sample(given[None].expand(k, t, d), mask_t, sample_noise(seeds, (t, d)),
                                     shipped.settings.steps, shipped.settings.temperature,
                                     start=torch.randn(k, t, d), start_time=0.0)
    assert torch.equal(plain, started)


@pytest.fixture(scope="module")
def bank_and_sampled():
    """The shipped models with neighbour starts from five balls of other sizes and places."""
    completer = Completer.from_checkpoints()
    balls = [(f"ball{i}", sphere_sdf_grid(64, r, center=(0.1 * i - 0.2, 0.0, 0.0)).astype(np.float32))
             for i, r in enumerate((0.3, 0.4, 0.5, 0.6, 0.7))]
    bank = RetrievalIndex.from_grids(completer, balls, progress=False)
    plain = SampledCompleter.over(completer)
    started = SampledCompleter.over(completer, settings=SamplingSettings(neighbour_time=0.9), neighbours=bank)
    return bank, plain, started


def test_neighbour_starts_keep_sample_zero_start_the_others_from_the_nearest_shapes_and_keep_the_given_tiles(
        bank_and_sampled):
    bank, plain, started = bank_and_sampled
    sdf = sphere_sdf_grid(64, 0.55, center=(0.1, 0.0, -0.05)).astype(np.float32)
    mask = task_mask("half", 4)
    a = started.sample(sdf, mask, k=4, seed=5)
    given = started.completer.encode_grid(sdf, which=~mask)
    nearest = bank.nearest_k(given.numpy(), mask, 3)
    assert a.starts == (None, *(bank.shape_ids[j] for j in nearest))
    assert a.seeds == tuple(sample_seed(5, i) for i in range(4)) and started.candidate_count(4) == 4
    # sample 0 is the draw from noise that the same seed gives without neighbours (to float rounding)
    free = plain.sample(sdf, mask, k=1, seed=5)
    torch.testing.assert_close(a.tokens[0], free.tokens[0], atol=1e-4, rtol=0)
    # a sample started late from a neighbour ends nearer that neighbour's tokens than the free draw does
    unknown = torch.from_numpy(mask)
    for i, j in enumerate(nearest, start=1):
        neighbour = torch.from_numpy(bank.tokens[j])[unknown]
        assert torch.dist(a.tokens[i][unknown], neighbour) < torch.dist(a.tokens[0][unknown], neighbour)
    for sample in a.samples:
        assert np.array_equal(grid_to_tiles(sample.sdf, 16)[~mask], grid_to_tiles(sdf, 16)[~mask])
    b = started.sample(sdf, mask, k=4, seed=5)
    assert all(np.array_equal(x.sdf, y.sdf) for x, y in zip(a.samples, b.samples))
    assert started.sample(sdf, mask, k=1, seed=5).starts == (None,)  # one sample: no neighbour to start from
    assert started.report()["neighbours"] == {"shapes": 5, "start_time": 0.9}
    assert plain.report()["neighbours"] is None
    # with_neighbours keeps every other setting and draws the same samples as a completer built with them
    again = plain.with_neighbours(bank)
    assert again.settings == plain.settings
    assert again.report() == plain.report() | {"neighbours": {"shapes": 5,
                                                              "start_time": plain.settings.neighbour_time}}
    assert again.with_neighbours(None).report() == plain.report()
    c = SampledCompleter.over(plain.completer, neighbours=bank).sample(sdf, mask, k=3, seed=2)
    assert c.starts == again.sample(sdf, mask, k=3, seed=2).starts
    assert torch.equal(c.tokens, again.sample(sdf, mask, k=3, seed=2).tokens)


def test_neighbour_starts_leave_out_the_excluded_shape_and_refuse_too_many_samples_in_one_line(bank_and_sampled):
    bank, _, started = bank_and_sampled
    sdf = sphere_sdf_grid(64, 0.5).astype(np.float32)
    mask = task_mask("r50", 4)
    nearest = bank.shape_ids[bank.nearest(started.completer.encode_grid(sdf, which=~mask).numpy(), mask)]
    assert nearest not in started.sample(sdf, mask, k=3, seed=0, exclude_id=nearest).starts
    with pytest.raises(ConfigError, match="the neighbours hold 5 other shapes; ask for at most 6 samples"):
        started.sample(sdf, mask, k=7)


def test_complete_and_evaluate_start_samples_from_the_neighbours_of_a_data_set(tmp_path, capsys):
    from completion_helpers import small_data_set_and_sampler
    from poclab.data.dataset import open_split

    root, pvae, slt, sampler = small_data_set_and_sampler(tmp_path)
    models = ["--vae", str(pvae), "--checkpoint", str(slt), "--sampler", str(sampler)]
    train_ids = {r.id for r in open_split(root, "train", 32)}
    test_shape = next(iter(open_split(root, "test", 32)))
    shape = tmp_path / "shape.npz"
    np.savez(shape, sdf=test_shape.sdf)
    code = cli_main(["complete", str(shape), "--task", "half", "--samples", "2", "--neighbours", str(root),
                     "-o", str(tmp_path / "out"), "--json", "--points", "300", *models])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"][0]["start"] is None and report["samples"][1]["start"] in train_ids
    assert report["neighbours"] == {"shapes": len(train_ids), "start_time": SamplingSettings().neighbour_time}
    code = cli_main(["evaluate", "--data", str(root), "--split", "test", "--tasks", "half", "--samples", "2",
                     "--neighbours", str(root), "--neighbour-time", "0.5", "--points", "300", "--json", *models])
    assert code == 0
    assert json.loads(capsys.readouterr().out)["sampling"]["neighbours"] == {"shapes": len(train_ids),
                                                                             "start_time": 0.5}
    for extra, message in ((["--neighbour-time", "0.5"], "add --neighbours DATA"),
                           (["--neighbours", str(root), "--neighbour-time", "1"], r"must be in \[0, 1\)")):
        assert cli_main(["complete", str(shape), "--task", "half", "--samples", "2", "-o", str(tmp_path / "x"),
                         *models, *extra]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and re.search(message, err)
