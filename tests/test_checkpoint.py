"""Checkpoints: round trip, atomic writes, and a CheckpointError for every kind of bad file."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from poclab.errors import CheckpointError
from poclab.models.checkpoint import (
    FORMAT_VERSION,
    build_model,
    default_checkpoint,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from conftest import small_config  # defined once in conftest; other test files still import it from here


@pytest.fixture()
def pvae_file(tmp_path):
    config = small_config()
    torch.manual_seed(0)
    model = build_model("pvae", config)
    path = save_checkpoint(tmp_path / "a.pt", model, config, "pvae", step=7, extra={"note": "x"})
    return path, model, config


def test_round_trip_restores_config_weights_and_outputs(pvae_file):
    path, model, config = pvae_file
    loaded = load_checkpoint(path, "pvae", expect_preset="small", expect_resolution=32)
    assert loaded.config == config and loaded.step == 7 and loaded.extra == {"note": "x"}
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.model.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    x = torch.randn(2, 1, 8, 8, 8)
    model.eval()
    assert torch.equal(model(x, sample=False)[0], loaded.model(x, sample=False)[0])


def test_slt_round_trip(tmp_path):
    config = small_config()
    model = build_model("slt", config)
    save_checkpoint(tmp_path / "s.pt", model, config, "slt", step=3)
    loaded = load_checkpoint(tmp_path / "s.pt", "slt")
    tokens, mask = torch.randn(1, 64, config.vae.token_dim), torch.zeros(1, 64, dtype=torch.bool)
    model.eval()
    assert torch.equal(model(tokens, mask), loaded.model(tokens, mask))


def test_write_is_atomic_and_leaves_no_temporary_files(pvae_file, monkeypatch):
    path, model, config = pvae_file
    before = path.read_bytes()

    def broken_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        save_checkpoint(path, model, config, "pvae", step=8)
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.pt"]


@pytest.mark.parametrize("problem", ["missing", "truncated", "text", "foreign_torch", "newer_version", "no_model"])
def test_bad_files_raise_checkpoint_error(pvae_file, tmp_path, problem):
    path, _, _ = pvae_file
    bad = tmp_path / "bad.pt"
    if problem == "truncated":
        bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif problem == "text":
        bad.write_text("not a checkpoint")
    elif problem == "foreign_torch":
        torch.save({"weight": torch.zeros(3)}, bad)
    elif problem in ("newer_version", "no_model"):
        payload = read_checkpoint(path)
        if problem == "newer_version":
            payload["format_version"] = FORMAT_VERSION + 1
        else:
            del payload["model"]
        torch.save(payload, bad)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(bad, "pvae")
    message = str(info.value)
    assert "\n" not in message and str(bad) in message


def test_wrong_kind_preset_and_resolution_are_refused(pvae_file, tmp_path):
    path, _, _ = pvae_file
    with pytest.raises(CheckpointError, match="slt one is needed"):
        load_checkpoint(path, "slt")
    with pytest.raises(CheckpointError, match="preset 'small', not 'tiny'"):
        load_checkpoint(path, "pvae", expect_preset="tiny")
    with pytest.raises(CheckpointError, match="resolution 32\\^3, not 64\\^3"):
        load_checkpoint(path, "pvae", expect_resolution=64)
    with pytest.raises(CheckpointError, match="unknown checkpoint kind"):
        load_checkpoint(path, "gan")


def test_weights_that_do_not_fit_the_config_are_refused(tmp_path):
    config = small_config()
    wider = dataclasses.replace(config, vae=dataclasses.replace(config.vae, encoder_channels=(4, 8, 16)))
    payload_model = build_model("pvae", wider)
    save_checkpoint(tmp_path / "w.pt", payload_model, wider, "pvae")
    payload = read_checkpoint(tmp_path / "w.pt")
    payload["config"] = config.to_dict()  # config says narrow, weights are wide
    torch.save(payload, tmp_path / "w.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(tmp_path / "w.pt", "pvae")


def test_default_checkpoint_paths():
    assert default_checkpoint("pvae").name == "tiny_pvae.pt"
    assert default_checkpoint("slt").parent.name == "weights"
    with pytest.raises(CheckpointError):
        default_checkpoint("other")


def test_shipped_weights_fit_in_30_megabytes_and_load_as_tiny():
    folder = default_checkpoint("pvae").parent
    files = sorted(folder.glob("*.pt"))
    kinds = ("pvae", "slt", "sampler")
    assert {default_checkpoint(kind) for kind in kinds} <= set(files)
    # the package's budget for weights, raised from 20 MB for the flow sampler
    assert sum(f.stat().st_size for f in files) <= 30_000_000
    for path, kind in ((default_checkpoint(kind), kind) for kind in kinds):
        assert load_checkpoint(path, kind).config.name == "tiny"
