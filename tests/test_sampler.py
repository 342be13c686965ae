"""The flow sampler of sampled completions: it starts as the SLT, its draws are seeded, it keeps the given tiles,
it finds both modes of a bimodal toy problem where a regression lands between them, and TMD against brute force."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from poclab.cli import main as cli_main
from poclab.complete.completer import Completer
from poclab.complete.sampling import SampledCompleter, check_sample_count, farthest_point_selection, sample_seed
from poclab.complete.sampling_settings import SamplingSettings
from poclab.errors import CheckpointError, ConfigError
from poclab.geometry.diversity import mesh_tmd, total_mutual_difference
from poclab.geometry.tiles import grid_to_tiles
from poclab.models.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from poclab.models.config import SLTConfig
from poclab.models.masks import task_mask
from poclab.models.sampler import DEFAULT_STEPS, FlowSampler, flow_matching_loss, sample_noise
from poclab.models.slt import SLT
from poclab.train.bimodal_toy import toy_outputs, train_toy_models
from poclab.train.engine import LossLog
from poclab.train.train_sampler import SamplerTrainConfig, initial_sampler, train_sampler
from poclab.train.train_slt import SLTTrainConfig, train_slt
from poclab.train.train_vae import VAETrainConfig, train_vae
from completion_helpers import perturbed, small_data_set_and_sampler
from conftest import sphere_sdf_grid, small_config

DEFAULTS = SamplingSettings()
# what a report records of sample 0 drawn with the defaults (``report()["first_sample"]``)
FIRST_SAMPLE = {"mean_time": DEFAULTS.mean_time, "flow_steps": DEFAULTS.first_steps,
                "temperature": DEFAULTS.first_temperature}


@pytest.fixture(scope="module")
def shipped() -> Completer:
    return Completer.from_checkpoints()


@pytest.fixture(scope="module")
def sampled(shipped) -> SampledCompleter:
    """The shipped P-VAE and SLT with an untrained sampler built from that SLT and perturbed."""
    return SampledCompleter(shipped, perturbed(FlowSampler.from_slt(shipped.slt)))


def test_a_sampler_built_from_an_slt_computes_its_function_whatever_the_state_and_time():
    torch.manual_seed(0)
    config = SLTConfig(token_dim=16, tiles_per_axis=2, width=32, heads=4, ff_dim=64, layers=2, dropout=0.0)
    slt = SLT(config).eval()
    sampler = FlowSampler.from_slt(slt).eval()
    tokens, mask = torch.randn(3, 8, 16), torch.rand(3, 8) < 0.5
    expected = slt(tokens, mask)
    for t in (0.0, 0.5, 1.0):
        state = 10 * torch.randn(3, 8, 16)
        torch.testing.assert_close(sampler(tokens, mask, state, torch.full((3,), t)), expected)
    drawn = sampler.sample(tokens, mask, torch.randn(3, 8, 16), steps=4)
    torch.testing.assert_close(drawn[mask], expected[mask])  # the mean at the unknown tokens
    assert torch.equal(drawn[~mask], tokens[~mask])  # the given tokens as they came


def test_a_sampler_built_from_a_double_precision_slt_keeps_its_precision_bit_for_bit():
    torch.manual_seed(0)
    config = SLTConfig(token_dim=4, tiles_per_axis=2, width=32, heads=4, ff_dim=64, layers=2, dropout=0.0)
    slt = SLT(config).double().eval()
    sampler = FlowSampler.from_slt(slt).eval()
    assert all(p.dtype == torch.float64 for p in sampler.parameters())
    tokens, mask = torch.randn(2, 8, 4, dtype=torch.float64), torch.rand(2, 8) < 0.5
    torch.testing.assert_close(sampler(tokens, mask, tokens, torch.full((2,), 0.5)), slt(tokens, mask),
                               rtol=1e-12, atol=1e-12)


def test_flow_matching_loss_reads_the_unknown_tokens_only_and_is_zero_for_a_perfect_prediction():
    class Oracle(torch.nn.Module):  # predicts x1 exactly: it reads the truth from tokens
        def forward(self, tokens, mask, state, t):
            return tokens

    tokens, noise, t = torch.randn(2, 8, 16), torch.randn(2, 8, 16), torch.rand(2)
    mask = torch.zeros(2, 8, dtype=torch.bool)
    mask[:, :3] = True
    loss, _ = flow_matching_loss(Oracle(), tokens, mask, noise, t, torch.tensor(2.0))
    assert loss.item() == 0.0

    class Zero(torch.nn.Module):
        def forward(self, tokens, mask, state, t):
            return torch.zeros_like(tokens)

    loss, _ = flow_matching_loss(Zero(), tokens, mask, noise, t, torch.tensor(2.0))
    expected = (tokens[mask] / 2.0).square().mean()  # the given tokens' errors do not count
    torch.testing.assert_close(loss, expected)


def test_samples_are_the_same_bytes_for_a_seed_differ_across_seeds_and_keep_the_given_tiles(sampled):
    sdf = sphere_sdf_grid(64, 0.55, center=(0.1, 0.0, -0.05)).astype(np.float32)
    mask = task_mask("half", 4)
    a = sampled.sample(sdf, mask, k=3, seed=7)
    b = sampled.sample(sdf, mask, k=3, seed=7)
    assert all(np.array_equal(x.sdf, y.sdf) for x, y in zip(a.samples, b.samples))
    assert torch.equal(a.tokens, b.tokens)
    other = sampled.sample(sdf, mask, k=3, seed=8)
    assert not torch.equal(other.tokens, a.tokens)
    assert not np.array_equal(a.samples[0].sdf, a.samples[1].sdf)  # two draws of one call differ too
    given = ~mask
    for sample in a.samples:
        assert np.array_equal(grid_to_tiles(sample.sdf, 16)[given], grid_to_tiles(sdf, 16)[given])
    # sample k does not depend on how many are drawn beside it (but for float rounding: the batch differs)
    one = sampled.sample(sdf, mask, k=1, seed=7)
    np.testing.assert_allclose(one.samples[0].sdf, a.samples[0].sdf, atol=1e-4, rtol=0)
    drawn = [sample_seed(7, i) for i in range(3 * sampled.settings.oversample)]  # the candidates' seeds
    assert a.seeds[0] == drawn[0] and set(a.seeds) <= set(drawn) and len(set(a.seeds)) == 3


def test_farthest_point_selection_spreads_points_on_a_line_and_matches_a_naive_loop():
    line = torch.arange(11.0)[:, None]  # points 0, 1, ..., 10 on a line
    assert farthest_point_selection(line, 3) == [0, 10, 5]  # the first, the far end, then the middle
    assert farthest_point_selection(line, 1) == [0]
    assert farthest_point_selection(torch.zeros(6, 3), 3) == [0, 1, 2]  # identical draws (temperature 0)

    def naive(points, k):  # the rule written out: max over candidates of min over the kept
        kept = [0]
        while len(kept) < k:
            gaps = [min(math.dist(points[i], points[j]) for j in kept) for i in range(len(points))]
            kept.append(max(range(len(points)), key=lambda i: (gaps[i], -i)))
        return kept

    features = torch.randn(30, 4, 5, generator=torch.Generator().manual_seed(0))  # [M, tokens, D]
    assert farthest_point_selection(features, 7) == naive(features.reshape(30, -1).tolist(), 7)
    for bad in (0, 31):
        with pytest.raises(ConfigError, match="cannot keep"):
            farthest_point_selection(features, bad)


def test_oversampling_keeps_k_spread_candidates_the_first_draw_first(shipped, sampled):
    sdf = sphere_sdf_grid(64, 0.55, center=(0.1, 0.0, -0.05)).astype(np.float32)
    mask = task_mask("oct", 4)
    given = shipped.encode_grid(sdf, which=~mask)
    seeds = [sample_seed(3, i) for i in range(4 * 4)]
    candidates = sampled.sample_tokens(given, mask, seeds)  # [16, T^3, D]
    picked = farthest_point_selection(candidates[:, torch.from_numpy(mask)], 4)
    spread = SampledCompleter(shipped, sampled.sampler, SamplingSettings(oversample=4)).sample(sdf, mask, k=4, seed=3)
    assert spread.seeds == tuple(seeds[i] for i in picked) and picked[0] == 0
    torch.testing.assert_close(spread.tokens, candidates[picked])
    plain = SampledCompleter(shipped, sampled.sampler, SamplingSettings(oversample=1)).sample(sdf, mask, k=4, seed=3)
    assert plain.seeds == tuple(seeds[:4])  # oversample 1: the first K draws, as drawn
    torch.testing.assert_close(plain.tokens[0], spread.tokens[0])  # sample 0 is the same either way
    one = SampledCompleter(shipped, sampled.sampler, SamplingSettings(oversample=4)).sample(sdf, mask, k=1, seed=3)
    assert one.seeds == (seeds[0],)  # one sample draws one candidate


def test_sample_zero_is_the_flow_from_the_slt_s_mean_and_the_others_are_draws_from_noise(shipped, sampled):
    given = torch.randn(64, shipped.config.slt.token_dim, generator=torch.Generator().manual_seed(2))
    mask = task_mask("r25", 4, seed=1)
    seeds = [sample_seed(4, i) for i in range(3)]
    k, (t, d) = 3, given.shape
    tokens = sampled.sample_tokens(given, mask, seeds)  # [3, T^3, D]
    mask_t = torch.from_numpy(mask)[None].expand(k, t)
    noise = sample_noise(seeds, (t, d))
    mean = shipped.predict_tokens(given, mask)
    first = sampled.sampler.sample(given[None], mask_t[:1], noise[:1], DEFAULTS.first_steps,
                                   DEFAULTS.first_temperature, mean[None], DEFAULTS.mean_time)
    torch.testing.assert_close(tokens[:1], first, atol=1e-5, rtol=0)
    free = sampled.sampler.sample(given[None].expand(k, t, d), mask_t, noise, DEFAULTS.steps, DEFAULTS.temperature)
    torch.testing.assert_close(tokens[1:], free[1:], atol=1e-5, rtol=0)
    assert not torch.allclose(tokens[0], free[0], atol=1e-3)  # the mean start moves sample 0
    # mean_time 0: sample 0 is the free draw too
    no_mean = SampledCompleter(shipped, sampled.sampler, SamplingSettings(mean_time=0.0))
    torch.testing.assert_close(no_mean.sample_tokens(given, mask, seeds), free, atol=1e-5, rtol=0)
    assert no_mean.report()["first_sample"] is None
    assert sampled.report()["first_sample"] == FIRST_SAMPLE
    # sample 0's temperature is its own: the others' does not move it, its own does
    hotter = SampledCompleter(shipped, sampled.sampler, SamplingSettings(temperature=0.9))
    hotter = hotter.sample_tokens(given, mask, seeds)
    torch.testing.assert_close(hotter[:1], tokens[:1], atol=1e-5, rtol=0)
    assert not torch.allclose(hotter[1:], tokens[1:], atol=1e-3)
    own = SampledCompleter(shipped, sampled.sampler, SamplingSettings(first_temperature=0.9))
    own = own.sample_tokens(given, mask, seeds)
    assert not torch.allclose(own[:1], tokens[:1], atol=1e-3)
    torch.testing.assert_close(own[1:], tokens[1:], atol=1e-5, rtol=0)


def test_the_number_of_samples_is_checked_in_one_line():
    for bad in (0, -2, 1.5, True, "3"):
        with pytest.raises(ConfigError, match="positive integer"):
            check_sample_count(bad, 64)
    with pytest.raises(ConfigError, match=r"ask for at most 10 samples"):
        check_sample_count(100, 64, free=2 * 10 * 12 * 64**3 + 5)
    assert check_sample_count(np.int64(4), 64, free=2**40) == 4


def test_tmd_equals_a_brute_force_reference_and_is_zero_for_identical_samples():
    rng = np.random.default_rng(0)
    sets = [rng.normal(size=(n, 3)) for n in (40, 55, 33, 47)]

    def brute_cd(a, b):
        d = np.linalg.norm(a[:, None] - b[None], axis=-1)
        return 1000 * (np.mean(d.min(axis=1) ** 2) + np.mean(d.min(axis=0) ** 2))

    k = len(sets)
    expected = np.mean([np.mean([brute_cd(sets[i], sets[j]) / 2.0**2 for j in range(k) if j != i])
                        for i in range(k)])
    assert total_mutual_difference(sets, diagonal=2.0) == pytest.approx(expected, rel=1e-12)
    assert total_mutual_difference([sets[0]] * 3) == 0.0
    assert total_mutual_difference(sets[:1]) is None
    assert total_mutual_difference([sets[0], np.empty((0, 3))]) == float("inf")


def test_mesh_tmd_grows_with_the_distance_between_two_spheres():
    import trimesh

    near = [trimesh.creation.icosphere(3, radius=0.5), trimesh.creation.icosphere(3, radius=0.5)]
    far = [near[0], near[1].copy().apply_translation((0.3, 0, 0))]
    same = mesh_tmd(near, near[0], points=4000)
    apart = mesh_tmd(far, near[0], points=4000)
    assert same < 0.05 * apart  # only the sampling of one sphere twice


def test_on_a_bimodal_toy_problem_the_sampler_draws_both_modes_and_the_slt_lands_between():
    models = train_toy_models(seed=0)
    regression, drawn = toy_outputs(models, n=64)
    a = models.mode
    assert np.abs(regression).max() < 0.5 * a  # the regression lies between the modes
    near_mode = np.abs(np.abs(drawn) - a) < 0.25 * a
    assert near_mode.mean() > 0.9  # samples land near a mode, not between
    assert (drawn > 0.5 * a).sum() >= 10 and (drawn < -0.5 * a).sum() >= 10  # and both modes are drawn
    # sample 0's start from the regression's mean, part of the way along the path, still lands on a mode, at the
    # temperature of the others and at its own lower one (which draws the two modes less evenly)
    for temperature in (1.0, DEFAULTS.first_temperature):
        from_mean = toy_outputs(models, n=64, mean_time=DEFAULTS.mean_time, steps=DEFAULTS.first_steps,
                                temperature=temperature)[1]
        assert (np.abs(np.abs(from_mean) - a) < 0.25 * a).mean() > 0.9, temperature
        fewest = 10 if temperature == 1.0 else 5  # the lower temperature draws the two modes less evenly
        assert (from_mean > 0.5 * a).sum() >= fewest and (from_mean < -0.5 * a).sum() >= fewest, temperature
    assert regression.dtype == drawn.dtype == np.float64 and torch.get_default_dtype() == torch.float32


def small_vae_and_slt(records, config, tmp_path):
    """Two steps each of a P-VAE and an SLT (tmp_path / "slt" / "slt.pt") over it; -> the P-VAE's file."""
    train_vae(config, records, tmp_path / "vae", VAETrainConfig(steps=2, batch=4, lr=3e-3, warmup=1,
                                                                surface_tiles=4, log_every=1), progress=False)
    vae = tmp_path / "vae" / "pvae.pt"
    train_slt(config, records, vae, tmp_path / "slt", SLTTrainConfig(steps=2, batch=2, lr=3e-3, warmup=1),
              cache_dir=tmp_path / "cache", progress=False)
    return vae


def test_train_sampler_learns_from_cached_latents_and_resumes_exactly(sphere_and_box_records, tmp_path):
    records, config = sphere_and_box_records, small_config()
    vae = small_vae_and_slt(records, config, tmp_path)
    init = str(tmp_path / "slt" / "slt.pt")
    settings = SamplerTrainConfig(steps=4, batch=2, lr=3e-3, warmup=1, log_every=1, init=init)
    train_sampler(config, records, vae, tmp_path / "a", settings, cache_dir=tmp_path / "cache", progress=False)
    train_sampler(config, records, vae, tmp_path / "b", replace(settings, stop_at=2), cache_dir=tmp_path / "cache",
                  progress=False)
    train_sampler(config, records, vae, tmp_path / "b", settings, cache_dir=tmp_path / "cache", resume=True,
                  progress=False)
    a = load_checkpoint(tmp_path / "a" / "sampler.pt", "sampler")
    b = load_checkpoint(tmp_path / "b" / "sampler.pt", "sampler")
    assert all(torch.equal(a.model.state_dict()[k], b.model.state_dict()[k]) for k in a.model.state_dict())
    assert a.model.noise_scale.item() > 0 and a.model.noise_scale.item() != 1.0  # the tokens' RMS, saved
    assert len(LossLog.read(tmp_path / "a" / "log.csv")) == 4
    assert a.extra["init_sha256"] and a.extra["pvae_sha256"]


def test_train_sampler_goes_on_from_a_sampler_and_learns_the_sdf_term(sphere_and_box_records, tmp_path):
    records, config = sphere_and_box_records, small_config()
    vae = small_vae_and_slt(records, config, tmp_path)
    first = SamplerTrainConfig(steps=2, batch=2, lr=3e-3, warmup=1, log_every=1, init=str(tmp_path / "slt" / "slt.pt"))
    train_sampler(config, records, vae, tmp_path / "first", first, cache_dir=tmp_path / "cache", progress=False)
    start = tmp_path / "first" / "sampler.pt"
    # a sampler --init is taken as it is: its weights and its noise scale
    stored = load_checkpoint(start, "sampler").model.state_dict()
    taken = initial_sampler(start, config)[0].state_dict()
    assert taken.keys() == stored.keys() and all(torch.equal(taken[k], stored[k]) for k in stored)
    runs = {}
    for name, weight in (("sdf", 1.0), ("plain", 0.0)):
        settings = replace(first, steps=3, init=str(start), sdf_weight=weight, sdf_tiles=2)
        train_sampler(config, records, vae, tmp_path / name, settings, cache_dir=tmp_path / "cache", progress=False)
        runs[name] = load_checkpoint(tmp_path / name / "sampler.pt", "sampler")
    rows = LossLog.read(tmp_path / "sdf" / "log.csv")
    assert len(rows) == 3 and all(row["l1_sdf"] > 0 and row["loss"] > row["flow"] for row in rows)
    assert "l1_sdf" not in LossLog.read(tmp_path / "plain" / "log.csv")[0]
    a, b = runs["sdf"].model.state_dict(), runs["plain"].model.state_dict()
    assert not all(torch.equal(a[k], b[k]) for k in a)  # the term is in the gradient
    assert runs["sdf"].model.noise_scale.item() == stored["noise_scale"].item()
    assert runs["sdf"].extra["init_sha256"] == file_sha256(start)


def test_a_foreign_init_is_refused(sphere_and_box_records, tmp_path):
    config = small_config()
    train_vae(config, sphere_and_box_records, tmp_path / "vae", VAETrainConfig(steps=1, batch=4, lr=3e-3, warmup=1,
                                                                               surface_tiles=4), progress=False)
    with pytest.raises(CheckpointError, match="needs an SLT or a flow sampler checkpoint"):
        initial_sampler(tmp_path / "vae" / "pvae.pt", config)


@pytest.fixture(scope="module")
def sampler_file(shipped, tmp_path_factory):
    """A sampler checkpoint over the shipped P-VAE: the shipped SLT's weights, perturbed (see :func:`perturbed`)."""
    path = tmp_path_factory.mktemp("sampler") / "sampler.pt"
    save_checkpoint(path, perturbed(FlowSampler.from_slt(shipped.slt)), shipped.config, "sampler")
    return path


def test_complete_samples_writes_one_mesh_per_sample_the_same_bytes_for_a_seed(sampler_file, tmp_path, capsys):
    shape = tmp_path / "ball.npz"
    np.savez(shape, sdf=sphere_sdf_grid(64, 0.5, center=(0.05, 0.0, 0.0)).astype(np.float32))
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        code = cli_main(["complete", str(shape), "--task", "half", "--samples", "3", "--seed", str(seed),
                         "--sampler", str(sampler_file), "-o", str(tmp_path / name), "--json", "--points", "5000"])
        assert code == 0
        runs[name] = json.loads(capsys.readouterr().out)
    files = lambda name: [(tmp_path / name / f"sample_{i:02d}.obj").read_bytes() for i in range(3)]  # noqa: E731
    assert files("a") == files("b") and files("a") != files("c")
    report = runs["a"]
    assert len(report["samples"]) == 3 and report["diversity"] > 0
    assert all(0 <= s["metrics"]["f1"] <= 1 for s in report["samples"])


def test_complete_samples_at_temperature_zero_are_one_shape_and_the_report_says_how_they_were_drawn(
        sampler_file, tmp_path, capsys):
    shape = tmp_path / "ball.npz"
    np.savez(shape, sdf=sphere_sdf_grid(64, 0.5, center=(0.05, 0.0, 0.0)).astype(np.float32))
    reports = {}
    for name, extra in (("cold", ["--temperature", "0", "--flow-steps", "3", "--mean-time", "0"]),
                        ("warm", ["--flow-steps", "3"]), ("cold_mean", ["--temperature", "0", "--flow-steps", "3"])):
        code = cli_main(["complete", str(shape), "--task", "half", "--samples", "3", "--sampler", str(sampler_file),
                         "-o", str(tmp_path / name), "--json", "--no-metrics", *extra])
        assert code == 0
        reports[name] = json.loads(capsys.readouterr().out)
    files = lambda name: [(tmp_path / name / f"sample_{i:02d}.obj").read_bytes() for i in range(3)]  # noqa: E731
    assert len(set(files("cold"))) == 1 and len(set(files("warm"))) == 3  # no noise: every draw the same
    # ... but sample 0 starts from the SLT's mean, unless --mean-time 0 says otherwise
    cold_mean = [trimesh.load(tmp_path / "cold_mean" / f"sample_{i:02d}.obj") for i in range(3)]
    def same(a, b):  # the same mesh to float rounding (samples 1 and 2 come from one batch of eleven draws)
        return a.vertices.shape == b.vertices.shape and np.allclose(a.vertices, b.vertices, atol=1e-4)

    assert same(cold_mean[1], cold_mean[2]) and not same(cold_mean[0], cold_mean[1])
    assert reports["cold"]["first_sample"] is None
    assert reports["cold_mean"]["first_sample"] == FIRST_SAMPLE
    assert (reports["cold"]["temperature"], reports["cold"]["flow_steps"]) == (0.0, 3)
    assert reports["cold"]["oversample"] == DEFAULTS.oversample
    assert len({s["seed"] for s in reports["cold"]["samples"]}) == 3  # identical draws, yet three kept, not one thrice
    assert (reports["warm"]["temperature"], reports["warm"]["flow_steps"]) == (DEFAULTS.temperature, 3)
    assert cli_main(["complete", str(shape), "--task", "half", "--samples", "2", "--sampler", str(sampler_file),
                     "-o", str(tmp_path / "text"), "--no-metrics", "--temperature", "0.25", "--flow-steps", "2"]) == 0
    assert (f"temperature 0.25, 2 flow steps, {2 * DEFAULTS.oversample} drawn, sample 0 from the SLT's mean at t "
            f"{DEFAULTS.mean_time:g} ({DEFAULTS.first_steps} steps, temperature {DEFAULTS.first_temperature:g})"
            ) in capsys.readouterr().out


@pytest.mark.parametrize("name, bad, message", [
    ("steps", 0, "steps must be a positive integer, got 0"),
    ("oversample", 2.0, "oversample must be a positive integer"),
    ("oversample", True, "oversample must be a positive integer"),
    ("first_steps", 1.5, "first_steps must be a positive integer"),
    ("temperature", -1, "temperature must be a number >= 0"),
    ("temperature", float("nan"), "temperature must be a number >= 0"),
    ("first_temperature", float("inf"), "first_temperature must be a number >= 0"),
    ("first_temperature", "0.3", "first_temperature must be a number >= 0"),
    ("mean_time", 1.0, r"mean_time must be in \[0, 1\), got 1.0; 0 draws sample 0 from noise alone"),
    ("mean_time", -0.1, r"mean_time must be in \[0, 1\)"),
    ("neighbour_time", 1.0, r"neighbour_time must be in \[0, 1\), got 1.0; 0 ignores the neighbour"),
])
def test_sampling_settings_out_of_range_are_refused_when_made(name, bad, message):
    with pytest.raises(ConfigError, match=message):
        SamplingSettings(**{name: bad})


def test_sampling_settings_are_frozen_floats_and_reported_as_the_reports_say(shipped):
    assert DEFAULTS.steps == DEFAULT_STEPS  # the flow sampler's own default
    settings = SamplingSettings(temperature=1, mean_time=0)
    assert type(settings.temperature) is float and not settings.first_from_mean and DEFAULTS.first_from_mean
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.steps = 3
    assert settings.report(7) == {"temperature": 1.0, "flow_steps": DEFAULTS.steps, "oversample": DEFAULTS.oversample,
                                  "neighbours": {"shapes": 7, "start_time": DEFAULTS.neighbour_time},
                                  "first_sample": None}
    assert DEFAULTS.report()["neighbours"] is None and DEFAULTS.report()["first_sample"] == FIRST_SAMPLE
    with pytest.raises(ConfigError, match="settings must be a SamplingSettings"):
        SampledCompleter(shipped, FlowSampler.from_slt(shipped.slt), {"steps": 2})


def test_the_command_line_s_sampling_flags_set_the_library_s_settings():
    from poclab.cli.common import sampling_settings

    flags = dict.fromkeys(("temperature", "flow_steps", "oversample", "neighbour_time", "mean_time", "first_steps",
                           "first_temperature"))
    assert sampling_settings(argparse.Namespace(**flags)) == SamplingSettings()
    given = sampling_settings(argparse.Namespace(**flags | {"flow_steps": 3, "first_temperature": 0.7}))
    assert given == replace(SamplingSettings(), steps=3, first_temperature=0.7)


def test_the_command_line_s_help_loads_no_torch():
    code = ("import sys\nfrom poclab.cli import main\ntry:\n    main(['complete', '--help'])\n"
            "except SystemExit:\n    pass\nprint('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "--first-temperature" in out.stdout, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"


@pytest.mark.parametrize("argv, message", [
    (["--samples", "0"], "positive integer"),
    (["--samples", "2", "--keep-given", "latents"], "drop them with --samples"),
    (["--sampler", "x.pt"], "add --samples K"),
    (["--temperature", "0.7"], "--temperature set the flow sampler of --samples K; add --samples K"),
    (["--samples", "2", "--temperature", "-1"], "--temperature must be a number >= 0"),
    (["--samples", "2", "--temperature", "nan"], "--temperature must be a number >= 0"),
    (["--samples", "2", "--flow-steps", "0"], "--flow-steps must be at least 1"),
    (["--oversample", "2"], "--oversample set the flow sampler of --samples K; add --samples K"),
    (["--samples", "2", "--oversample", "0"], "--oversample must be at least 1"),
    (["--samples", "2", "--mean-time", "1"], "--mean-time must be in [0, 1)"),
    (["--samples", "2", "--first-steps", "0"], "--first-steps must be at least 1"),
    (["--samples", "2", "--first-temperature", "-1"], "--first-temperature must be a number >= 0"),
    (["--first-temperature", "0.2"], "--first-temperature set the flow sampler of --samples K; add --samples K"),
    (["--samples", "2", "--mean-time", "0", "--first-temperature", "0.2"],
     "--first-temperature sets sample 0's draw from the SLT's mean, which --mean-time 0 leaves out"),
    (["--samples", "2", "--mean-time", "0", "--first-steps", "2"],
     "--first-steps sets sample 0's draw from the SLT's mean, which --mean-time 0 leaves out"),
])
def test_complete_samples_refuses_bad_input_in_one_line(argv, message, tmp_path, capsys):
    shape = tmp_path / "ball.npz"
    np.savez(shape, sdf=sphere_sdf_grid(64, 0.5).astype(np.float32))
    code = cli_main(["complete", str(shape), "--task", "half", "-o", str(tmp_path / "out"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_evaluate_with_samples_adds_the_sampler_rows_with_tmd(tmp_path, capsys):
    root, pvae, slt, sampler = small_data_set_and_sampler(tmp_path)
    code = cli_main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--split", "test",
                     "--tasks", "half,r50", "--samples", "2", "--sampler", str(sampler), "--points", "300", "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    rows = {(r["method"], r["task"]): r for r in report["rows"]}
    for task in ("half", "r50"):
        assert [r["method"] for r in report["rows"] if r["task"] == task] == [
            "SLT", "sampler", "sampler best of 2", "input only", "retrieval", "retrieval best of 2", "paper"]
        cd = lambda method: rows[(method, task)]["metrics"]["cd"]  # noqa: E731
        assert cd("sampler best of 2") <= cd("sampler") and cd("retrieval best of 2") <= cd("retrieval")
        assert rows[("sampler", task)]["metrics"]["tmd"] is not None
        assert rows[("SLT", task)]["metrics"]["tmd"] is None
    assert report["sampling"] == {"temperature": DEFAULTS.temperature, "flow_steps": DEFAULT_STEPS,
                                  "oversample": DEFAULTS.oversample, "neighbours": None,
                                  "first_sample": FIRST_SAMPLE}
    assert cli_main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt),
                     "--samples", "0"]) == 2
    assert "positive number of samples" in capsys.readouterr().err
    assert cli_main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt),
                     "--flow-steps", "4"]) == 2
    assert "--flow-steps set the flow sampler of --samples K" in capsys.readouterr().err


def test_both_presets_have_a_sampler_of_the_slt_s_size_plus_its_state_and_time_inputs():
    from poclab.models.config import ModelConfig

    for name in ("tiny", "paper"):
        config = ModelConfig.preset(name).slt
        with torch.device("meta"):  # the paper's is 2 GB of weights: shapes only
            sampler, slt = FlowSampler(config), SLT(config)
        extra = sum(p.numel() for p in sampler.parameters()) - sum(p.numel() for p in slt.parameters())
        d, w = config.token_dim, config.width
        assert extra == (d * w + w) + 2 * (w * w + w)  # state_in, then the time MLP's two layers
