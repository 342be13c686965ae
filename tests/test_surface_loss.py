"""The decoded-SDF training term: against a voxel-by-voxel loop, its weighting, where gradients go, and the
training runs that use it (reproducible; runs without it record the settings they always did)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from poclab.errors import ConfigError
from poclab.models.checkpoint import build_model, load_checkpoint
from poclab.models.pvae import PVAE, latents_from_tokens
from poclab.models.surface_loss import decoded_sdf_loss, pick_surface_tiles
from poclab.train.engine import LossLog
from poclab.train.train_slt import SLTTrainConfig, train_slt
from poclab.train.train_vae import train_vae
from conftest import small_config
from test_train import records, vae_settings  # noqa: F401 (records is a fixture)


@pytest.fixture()
def pvae():
    torch.manual_seed(0)
    model = build_model("pvae", small_config()).eval()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model


def test_picks_are_masked_surface_tiles_at_most_per_shape_and_seeded():
    mask = torch.tensor([[True, True, True, False, True], [False, False, False, False, False]])
    surface = torch.tensor([[True, False, True, True, True], [True, True, True, True, True]])
    picks = pick_surface_tiles(mask, surface, 2, np.random.default_rng(0))
    assert len(picks) == 2 and set(picks[:, 0].tolist()) == {0}
    assert set(picks[:, 1].tolist()) <= {0, 2, 4}  # masked and with surface: never tile 1 (empty) or 3 (given)
    again = pick_surface_tiles(mask, surface, 2, np.random.default_rng(0))
    assert torch.equal(picks, again)
    assert len(pick_surface_tiles(mask, surface, 10, np.random.default_rng(0))) == 3
    with pytest.raises(ConfigError):
        pick_surface_tiles(mask, surface, 0, np.random.default_rng(0))


def test_loss_matches_a_voxel_loop_and_weighs_inside_voxels(pvae):
    config = pvae.config
    p, d = config.tile_size, config.token_dim
    rng = np.random.default_rng(1)
    pred = torch.from_numpy(rng.normal(size=(2, 3, d)).astype(np.float32))
    truth = torch.from_numpy(rng.uniform(-1, 1, size=(2, 3, p, p, p)).astype(np.float32))
    picks = torch.tensor([[0, 2], [1, 0], [1, 1]])
    got = decoded_sdf_loss(pvae, pred, truth, picks, inside_weight=2.0)
    total, count = 0.0, 0
    for b, t in picks.tolist():
        decoded = pvae.decode(latents_from_tokens(pred[b, t][None], config.latent_channels))[0, 0].numpy()
        target = np.clip(truth[b, t].numpy(), -config.clamp, config.clamp)
        for value, wanted in zip(decoded.ravel(), target.ravel()):
            total += (3.0 if wanted < 0 else 1.0) * abs(float(value) - float(wanted))
            count += 1
    assert float(got) == pytest.approx(total / count, rel=1e-5)
    # inside_weight 0 is the plain L1 of the decoded tiles
    plain = decoded_sdf_loss(pvae, pred, truth, picks, inside_weight=0.0)
    decoded = pvae.decode(latents_from_tokens(pred[picks[:, 0], picks[:, 1]], config.latent_channels))[:, 0]
    target = truth[picks[:, 0], picks[:, 1]].clamp(-config.clamp, config.clamp)
    assert float(plain) == pytest.approx(float((decoded - target).abs().mean()), rel=1e-6)
    assert float(got) > float(plain)


def test_gradients_reach_the_picked_tokens_only_and_not_the_decoder(pvae):
    config = pvae.config
    pred = torch.randn(2, 3, config.token_dim, requires_grad=True)
    truth = torch.randn(2, 3, config.tile_size, config.tile_size, config.tile_size)
    decoded_sdf_loss(pvae, pred, truth, torch.tensor([[1, 2]]), 2.0).backward()
    touched = pred.grad.abs().sum(dim=-1) > 0  # [2, 3]
    assert touched[1, 2] and touched.sum() == 1
    assert all(p.grad is None for p in pvae.parameters())
    empty = decoded_sdf_loss(pvae, pred, truth, torch.zeros(0, 2, dtype=torch.long), 2.0)
    assert empty.detach().item() == 0.0 and empty.requires_grad


def test_training_with_the_term_logs_it_and_is_reproducible(records, tmp_path):  # noqa: F811
    config = small_config()
    train_vae(config, records, tmp_path / "vae", vae_settings(steps=2), progress=False)
    vae = tmp_path / "vae" / "pvae.pt"
    settings = SLTTrainConfig(steps=3, batch=2, lr=3e-3, warmup=1, log_every=1, sdf_weight=1.0, sdf_tiles=2)
    for run in ("a", "b"):
        train_slt(config, records, vae, tmp_path / run, settings, cache_dir=tmp_path / "cache", progress=False)
    rows = LossLog.read(tmp_path / "a" / "log.csv")
    assert len(rows) == 3 and all(np.isfinite(row["l1_sdf"]) and row["l1_sdf"] > 0 for row in rows)
    a, b = (load_checkpoint(tmp_path / run / "slt.pt", "slt").model.state_dict() for run in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)  # b read the ground-truth tiles a cached
    assert len(list((tmp_path / "cache").glob("truth-*.npy"))) == 1
    # the same batches and masks without the term give other weights: the term is in the gradient
    plain = SLTTrainConfig(steps=3, batch=2, lr=3e-3, warmup=1, log_every=1)
    train_slt(config, records, vae, tmp_path / "c", plain, cache_dir=tmp_path / "cache", progress=False)
    c = load_checkpoint(tmp_path / "c" / "slt.pt", "slt").model.state_dict()
    assert not all(torch.equal(a[k], c[k]) for k in a)
    assert "l1_sdf" not in LossLog.read(tmp_path / "c" / "log.csv")[0]
    assert load_checkpoint(tmp_path / "c" / "slt.pt", "slt").extra["train"]["sdf_weight"] == 0.0
    assert load_checkpoint(tmp_path / "a" / "slt.pt", "slt").extra["train"]["sdf_weight"] == 1.0


def test_bad_weights_are_refused():
    with pytest.raises(ConfigError, match="SDF loss weights"):
        SLTTrainConfig(sdf_weight=-1.0)
    with pytest.raises(ConfigError, match="sdf_tiles"):
        SLTTrainConfig(sdf_weight=1.0, sdf_tiles=0)
