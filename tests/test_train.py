"""Training: loss goes down, resume replays an uninterrupted run bit for bit, two gloo processes agree, bad input."""

from __future__ import annotations

import os
import signal
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from poclab.cli import main as cli_main
from poclab.errors import CheckpointError
from poclab.geometry.tile_sampling import normalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles
from poclab.models.checkpoint import file_sha256, load_checkpoint, read_checkpoint
from poclab.train.cache_keys import dataset_fingerprint
from poclab.train.engine import LossLog, cosine_lr
from poclab.train.tile_bank import SOURCE_GRID, TileBankConfig, bank_manifest, build_tile_bank
from poclab.train.train_slt import SLTTrainConfig, train_slt
from poclab.train.train_vae import VAETrainConfig, train_vae
from conftest import MeshRecord, free_port, join_or_fail
from test_checkpoint import small_config

RESOLUTION = 32


@pytest.fixture(scope="module")
def records(sphere_and_box_records) -> list[MeshRecord]:
    """The two training shapes of conftest at 32^3 (RESOLUTION)."""
    return sphere_and_box_records


def vae_settings(**changes) -> VAETrainConfig:
    base = dict(steps=4, batch=4, lr=3e-3, warmup=1, surface_tiles=4, log_every=1, checkpoint_every=100)
    return VAETrainConfig(**{**base, **changes})


def weights(path: Path, kind: str) -> dict[str, torch.Tensor]:
    return load_checkpoint(path, kind).model.state_dict()


def test_cosine_schedule_warms_up_then_decays():
    lrs = [cosine_lr(s, 1.0, warmup=4, total=20) for s in range(20)]
    assert lrs[:4] == [0.25, 0.5, 0.75, 1.0]
    assert all(a >= b for a, b in zip(lrs[3:], lrs[4:])) and lrs[-1] < 0.01


def test_tile_bank_holds_normalized_grid_tiles_and_is_reused(records, tmp_path):
    config = TileBankConfig(tile_size=8, resolution=RESOLUTION, surface_tiles=5, seed=1)
    bank = build_tile_bank(records, config, tmp_path)
    assert len(bank) == len(records) * (64 + 5)
    grid = bank.values[(bank.shape == 1) & (bank.source == SOURCE_GRID)].astype(np.float32)
    expected = normalize_grid_tiles(grid_to_tiles(records[1].sdf, 8), RESOLUTION)
    np.testing.assert_allclose(grid, expected, atol=4e-3)  # float16 storage
    assert bank_manifest(bank)["float16_max_error_near_surface"] < 1e-3
    again = build_tile_bank(records, config, tmp_path)  # found in the cache, not rebuilt
    assert again.directory == bank.directory and np.array_equal(again.values, bank.values)
    other = build_tile_bank(records, TileBankConfig(8, RESOLUTION, 5, seed=2), tmp_path)
    assert other.directory != bank.directory


def test_vae_loss_decreases_when_overfitting(records, tmp_path):
    train_vae(small_config(), records[:1], tmp_path / "run", vae_settings(steps=20, lr=1e-2), progress=False)
    losses = [row["loss"] for row in LossLog.read(tmp_path / "run" / "log.csv")]
    assert len(losses) == 20 and np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


def test_resume_replays_the_uninterrupted_run_bit_for_bit(records, tmp_path):
    config, cache = small_config(), tmp_path / "cache"
    full = train_vae(config, records, tmp_path / "full", vae_settings(), cache_dir=cache, progress=False)
    stopped = train_vae(config, records, tmp_path / "part", vae_settings(max_minutes=0.0), cache_dir=cache,
                        progress=False)
    assert full.finished and not stopped.finished and stopped.step == 1
    assert not (tmp_path / "part" / "pvae.pt").exists()
    train_vae(config, records, tmp_path / "part", vae_settings(), cache_dir=cache, resume=True, progress=False)
    assert LossLog.read(tmp_path / "part" / "log.csv") == LossLog.read(tmp_path / "full" / "log.csv")
    a, b = weights(tmp_path / "full" / "pvae.pt", "pvae"), weights(tmp_path / "part" / "pvae.pt", "pvae")
    assert all(torch.equal(a[k], b[k]) for k in a)
    train_vae(config, records, tmp_path / "seed1", vae_settings(steps=1, seed=1), cache_dir=cache, progress=False)
    first = LossLog.read(tmp_path / "full" / "log.csv")[0]
    assert LossLog.read(tmp_path / "seed1" / "log.csv")[0]["loss"] != first["loss"]


def test_a_setting_missing_from_a_saved_run_reads_as_its_default(records, tmp_path):
    # A run saved before a setting existed records no value for it; it resumes as if it had recorded the default.
    config, cache = small_config(), tmp_path / "cache"
    train_vae(config, records, tmp_path / "full", vae_settings(), cache_dir=cache, progress=False)
    train_vae(config, records, tmp_path / "part", vae_settings(stop_at=2), cache_dir=cache, progress=False)
    path = tmp_path / "part" / "checkpoint.pt"
    payload = read_checkpoint(path)
    assert payload["extra"]["train"]["far_weight"] == VAETrainConfig.far_weight
    del payload["extra"]["train"]["far_weight"], payload["extra"]["train"]["kl_weight"]
    torch.save(payload, path)
    train_vae(config, records, tmp_path / "part", vae_settings(), cache_dir=cache, resume=True, progress=False)
    a, b = weights(tmp_path / "full" / "pvae.pt", "pvae"), weights(tmp_path / "part" / "pvae.pt", "pvae")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # a setting that differs from the recorded one (or from the default where none is recorded) is refused
    with pytest.raises(CheckpointError, match=r"far_weight: 0\.1 -> 0\.5"):
        train_vae(config, records, tmp_path / "part", vae_settings(steps=6, far_weight=0.5), cache_dir=cache,
                  resume=True, progress=False)


@pytest.fixture
def python_sigint():
    """SIGINT raises KeyboardInterrupt during the test, whatever the test runner set (a worker may ignore it)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_checkpoints_the_steps_done_then_interrupts_and_the_run_resumes_exactly(records, tmp_path,
                                                                                      python_sigint):
    config, cache = small_config(), tmp_path / "cache"
    full = train_vae(config, records, tmp_path / "full", vae_settings(), cache_dir=cache, progress=False)

    def ctrl_c_in_the_second_step(row):
        if row["step"] == 1:
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        train_vae(config, records, tmp_path / "cut", vae_settings(), cache_dir=cache, progress=False,
                  on_log=ctrl_c_in_the_second_step)
    assert read_checkpoint(tmp_path / "cut" / "checkpoint.pt")["step"] == 2  # not the periodic one (every 100)
    assert not (tmp_path / "cut" / "pvae.pt").exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the previous handler is back
    train_vae(config, records, tmp_path / "cut", vae_settings(), cache_dir=cache, resume=True, progress=False)
    a, b = weights(tmp_path / "full" / "pvae.pt", "pvae"), weights(tmp_path / "cut" / "pvae.pt", "pvae")
    assert full.finished and all(torch.equal(a[k], b[k]) for k in a)


def test_ctrl_c_in_the_last_step_ends_a_finished_run_and_an_ignored_sigint_stays_ignored(records, tmp_path,
                                                                                          python_sigint):
    def ctrl_c_in_step(index):
        return lambda row: signal.raise_signal(signal.SIGINT) if row["step"] == index else None

    config, cache = small_config(), tmp_path / "cache"
    last = train_vae(config, records, tmp_path / "last", vae_settings(), cache_dir=cache, progress=False,
                     on_log=ctrl_c_in_step(3))  # the last of 4 steps: nothing is left to resume
    assert last.finished and (tmp_path / "last" / "pvae.pt").exists()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as for a job a script started with `&`
    ignored = train_vae(config, records, tmp_path / "ignored", vae_settings(), cache_dir=cache, progress=False,
                        on_log=ctrl_c_in_step(1))
    assert ignored.finished and signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_a_second_ctrl_c_interrupts_at_once(records, tmp_path, python_sigint):
    def two_ctrl_c(row):
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)  # acts now, inside this step: no checkpoint is written

    with pytest.raises(KeyboardInterrupt):
        train_vae(small_config(), records, tmp_path / "run", vae_settings(), cache_dir=tmp_path / "cache",
                  progress=False, on_log=two_ctrl_c)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_stop_at_cuts_a_run_that_resumes_exactly_and_exports_to_weights(records, tmp_path):
    config, cache = small_config(), tmp_path / "cache"
    full = train_vae(config, records, tmp_path / "full", vae_settings(), cache_dir=cache, progress=False)
    cut = train_vae(config, records, tmp_path / "cut", vae_settings(stop_at=2), cache_dir=cache, progress=False)
    assert not cut.finished and cut.step == 2
    exported = tmp_path / "cut.pt"
    assert cli_main(["export", str(tmp_path / "cut" / "checkpoint.pt"), "-o", str(exported)]) == 0
    shipped = load_checkpoint(exported, "pvae")
    assert shipped.step == 2 and shipped.optimizer_state is None and shipped.extra["exported_from_step"] == 2
    half = tmp_path / "cut-half.pt"
    assert cli_main(["export", str(tmp_path / "cut" / "checkpoint.pt"), "-o", str(half), "--half"]) == 0
    stored = read_checkpoint(half)["model"]
    assert {v.dtype for v in stored.values() if v.is_floating_point()} == {torch.float16}
    small = load_checkpoint(half, "pvae").model.state_dict()
    for key, value in shipped.model.state_dict().items():
        assert small[key].dtype == value.dtype  # loaded back into the float32 model
        torch.testing.assert_close(small[key], value, rtol=1e-3, atol=1e-4)
    train_vae(config, records, tmp_path / "cut", vae_settings(), cache_dir=cache, resume=True, progress=False)
    a, b = weights(tmp_path / "full" / "pvae.pt", "pvae"), weights(tmp_path / "cut" / "pvae.pt", "pvae")
    assert full.finished and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_another_config_or_missing_run(records, tmp_path):
    train_vae(small_config(), records, tmp_path / "run", vae_settings(steps=1), progress=False)
    with pytest.raises(CheckpointError, match="already holds a run"):
        train_vae(small_config(), records, tmp_path / "run", vae_settings(steps=1), progress=False)
    with pytest.raises(CheckpointError, match="name: 'small' -> 'other'"):
        train_vae(small_config("other"), records, tmp_path / "run", vae_settings(steps=1), resume=True)
    config = small_config()
    with pytest.raises(CheckpointError, match=r"another configuration .*vae\.clamp: 0\.5 -> 0\.25"):
        train_vae(replace(config, vae=replace(config.vae, clamp=0.25)), records, tmp_path / "run",
                  vae_settings(steps=1), resume=True)
    # the SLT section does not concern a P-VAE run: it resumes (here: finds its last step done)
    deeper = replace(config, slt=replace(config.slt, layers=2))
    train_vae(deeper, records, tmp_path / "run", vae_settings(steps=1), resume=True, progress=False)
    with pytest.raises(CheckpointError, match="other settings"):
        train_vae(small_config(), records, tmp_path / "run", vae_settings(steps=1, lr=1.0), resume=True)
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train_vae(small_config(), records, tmp_path / "none", vae_settings(), resume=True)
    with pytest.raises(CheckpointError, match=r"other inputs \(the training shapes \(--data\) differ"):
        train_vae(small_config(), records[:1], tmp_path / "run", vae_settings(steps=1), resume=True)


def test_slt_trains_on_cached_latents_and_resumes_exactly(records, tmp_path):
    config = small_config()
    train_vae(config, records, tmp_path / "vae", vae_settings(steps=2), progress=False)
    vae = tmp_path / "vae" / "pvae.pt"
    settings = SLTTrainConfig(steps=30, batch=2, lr=3e-3, warmup=2, log_every=1)
    train_slt(config, records, vae, tmp_path / "slt", settings, cache_dir=tmp_path / "cache", progress=False)
    losses = [row["loss"] for row in LossLog.read(tmp_path / "slt" / "log.csv")]
    assert np.isfinite(losses).all() and np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])
    assert len(list((tmp_path / "cache").glob("latents-*.npy"))) == 1
    # the targets are the frozen P-VAE's posterior means of every tile of the complete shapes, in token order
    cached = np.load(next((tmp_path / "cache").glob("latents-*.npy")))
    pvae = load_checkpoint(vae, "pvae").model.eval()
    for record, latents in zip(records, cached):
        tiles = torch.from_numpy(normalize_grid_tiles(grid_to_tiles(record.sdf, config.tile_size),
                                                      RESOLUTION)).float()
        with torch.no_grad():
            means = torch.stack([pvae.encode(tile[None, None]).mode().flatten() for tile in tiles])  # [T, C*8]
        np.testing.assert_allclose(latents, means.numpy(), atol=1e-5, rtol=0)

    short = SLTTrainConfig(steps=4, batch=2, lr=3e-3, warmup=2, log_every=1)
    train_slt(config, records, vae, tmp_path / "a", short, cache_dir=tmp_path / "cache", progress=False)
    train_slt(config, records, vae, tmp_path / "b", replace(short, max_minutes=0.0), cache_dir=tmp_path / "cache",
              progress=False)
    train_slt(config, records, vae, tmp_path / "b", short, cache_dir=tmp_path / "cache", resume=True, progress=False)
    a, b = weights(tmp_path / "a" / "slt.pt", "slt"), weights(tmp_path / "b" / "slt.pt", "slt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert load_checkpoint(tmp_path / "a" / "slt.pt", "slt").extra["pvae_sha256"]
    # a resume reads the latents of the P-VAE and the shapes it started with, or says which input changed
    train_vae(config, records, tmp_path / "vae2", vae_settings(steps=1), progress=False)
    with pytest.raises(CheckpointError, match=r"other inputs \(the P-VAE \(--vae\) differ"):
        train_slt(config, records, tmp_path / "vae2" / "pvae.pt", tmp_path / "b", replace(short, steps=6),
                  cache_dir=tmp_path / "cache", resume=True, progress=False)
    with pytest.raises(CheckpointError, match=r"the training shapes \(--data\)"):
        train_slt(config, records[:1], vae, tmp_path / "b", replace(short, steps=6), cache_dir=tmp_path / "cache",
                  resume=True, progress=False)


def test_slt_init_starts_from_another_run_grows_shallower_ones_and_refuses_other_architectures(records, tmp_path):
    config = small_config(RESOLUTION)
    train_vae(config, records, tmp_path / "vae", vae_settings(steps=2), progress=False)
    vae, cache = tmp_path / "vae" / "pvae.pt", tmp_path / "cache"
    first = SLTTrainConfig(steps=4, batch=2, lr=3e-3, warmup=2, log_every=1)
    train_slt(config, records, vae, tmp_path / "a", first, cache_dir=cache, progress=False)
    start = tmp_path / "a" / "slt.pt"
    # With a vanishing learning rate the fine-tuned weights are the initial checkpoint's, and not a fresh start's.
    still = SLTTrainConfig(steps=1, batch=2, lr=1e-12, warmup=0, log_every=1, seed=5)
    train_slt(config, records, vae, tmp_path / "c", replace(still, init=str(start)), cache_dir=cache, progress=False)
    train_slt(config, records, vae, tmp_path / "fresh", still, cache_dir=cache, progress=False)
    a, c, fresh = (weights(tmp_path / d / "slt.pt", "slt") for d in ("a", "c", "fresh"))
    assert all(torch.allclose(a[k], c[k], atol=1e-6) for k in a)
    assert not all(torch.allclose(a[k], fresh[k], atol=1e-3) for k in a)
    extra = load_checkpoint(tmp_path / "c" / "slt.pt", "slt").extra
    assert extra["init_sha256"] and extra["train_shapes"] == len(records)
    assert extra["train_data_sha256"] == dataset_fingerprint(records)  # what evaluate's retrieval note compares
    assert extra["train"]["init"] == str(start)
    # an export keeps the init's file name, not the trainer's directories (init_sha256 still names its bytes)
    assert cli_main(["export", str(tmp_path / "c" / "slt.pt"), "-o", str(tmp_path / "c.pt"), "--half"]) == 0
    shared = load_checkpoint(tmp_path / "c.pt", "slt").extra
    assert shared["train"]["init"] == "slt.pt" and str(tmp_path) not in repr(shared)
    assert shared["init_sha256"] == extra["init_sha256"]
    # the lineage names every stage behind a checkpoint, oldest first: here run a, then (from c's export) run c
    assert extra["lineage"] == [dict(sha256=file_sha256(start), step=4, train_shapes=len(records),
                                     train_data_sha256=dataset_fingerprint(records), targets="means",
                                     pvae_sha256=file_sha256(vae), train=extra["lineage"][0]["train"])]
    assert extra["lineage"][0]["train"]["steps"] == 4 and extra["lineage"][0]["train"]["init"] is None
    train_slt(config, records, vae, tmp_path / "g", replace(still, init=str(tmp_path / "c.pt")), cache_dir=cache,
              progress=False)
    lineage = load_checkpoint(tmp_path / "g" / "slt.pt", "slt").extra["lineage"]
    assert [entry["sha256"] for entry in lineage] == [file_sha256(start), file_sha256(tmp_path / "c.pt")]
    assert lineage[1]["init_sha256"] == file_sha256(start) and lineage[1]["train"]["init"] == "slt.pt"
    assert str(tmp_path) not in repr(lineage)

    # A preset with more layers grows the initial SLT (grow_depth): the same function before any update.
    deeper = replace(config, slt=replace(config.slt, layers=config.slt.layers + 1))
    train_slt(deeper, records, vae, tmp_path / "d", replace(still, init=str(start)), cache_dir=cache, progress=False)
    shallow, grown = (load_checkpoint(tmp_path / d / "slt.pt", "slt").model.eval() for d in ("a", "d"))
    assert len(grown.blocks.layers) == len(shallow.blocks.layers) + 1
    assert load_checkpoint(tmp_path / "d" / "slt.pt", "slt").extra["init_layers"] == config.slt.layers
    tokens, mask = torch.randn(3, config.n_tokens, config.slt.token_dim), torch.rand(3, config.n_tokens) < 0.5
    with torch.no_grad():
        torch.testing.assert_close(grown(tokens, mask), shallow(tokens, mask), atol=1e-5, rtol=0)
    wider = replace(config, slt=replace(config.slt, ff_dim=2 * config.slt.ff_dim))
    for other, init in ((config, tmp_path / "d" / "slt.pt"), (wider, start)):  # fewer layers; another ff size
        with pytest.raises(CheckpointError, match="another architecture"):
            train_slt(other, records, vae, tmp_path / "x", replace(still, init=str(init)), cache_dir=cache,
                      progress=False)
    with pytest.raises(CheckpointError, match="pvae checkpoint"):
        train_slt(config, records, vae, tmp_path / "e", replace(still, init=str(vae)), cache_dir=cache,
                  progress=False)


def test_vae_init_starts_from_another_run_and_refuses_other_architectures(records, tmp_path):
    config = small_config(RESOLUTION)
    cache = tmp_path / "cache"
    train_vae(config, records, tmp_path / "a", vae_settings(steps=3), cache_dir=cache, progress=False)
    start = tmp_path / "a" / "pvae.pt"
    # With a vanishing learning rate the fine-tuned weights are the initial checkpoint's, and not a fresh start's
    # (BatchNorm's running statistics move without the optimizer, so only the learned weights are compared).
    still = vae_settings(steps=1, lr=1e-12, warmup=0, seed=5, kl_weight=1e-3)
    train_vae(config, records, tmp_path / "c", replace(still, init=str(start)), cache_dir=cache, progress=False)
    train_vae(config, records, tmp_path / "fresh", still, cache_dir=cache, progress=False)
    a, c, fresh = (weights(tmp_path / d / "pvae.pt", "pvae") for d in ("a", "c", "fresh"))
    learned = [k for k in a if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert all(torch.allclose(a[k], c[k], atol=1e-6) for k in learned)
    assert not all(torch.allclose(a[k], fresh[k], atol=1e-3) for k in learned)
    extra = load_checkpoint(tmp_path / "c" / "pvae.pt", "pvae").extra
    assert extra["init_sha256"] == file_sha256(start) and extra["train"]["init"] == str(start)
    assert extra["train"]["kl_weight"] == 1e-3
    wider = replace(config, vae=replace(config.vae, encoder_channels=tuple(2 * c for c in config.vae.encoder_channels)))
    with pytest.raises(CheckpointError, match="another architecture.*encoder_channels"):
        train_vae(wider, records, tmp_path / "x", replace(still, init=str(start)), cache_dir=cache, progress=False)
    assert not (tmp_path / "x").exists()  # refused before the run directory is made
    with pytest.raises(CheckpointError):
        train_vae(config, records, tmp_path / "y", replace(still, init=str(tmp_path / "missing.pt")),
                  cache_dir=cache, progress=False)


def _ddp_worker(rank: int, port: int, run_dir: str, records: list[MeshRecord], vae: str | None = None) -> None:
    """One rank of a two-process run: the P-VAE's, or with ``vae`` the SLT's over that P-VAE's cached latents. The
    warnings it raised go to ``rank<r>.warnings``, one per line."""
    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if vae is None:
            settings = vae_settings(steps=3)
            result = train_vae(small_config(), records, run_dir, settings, progress=False)
        else:
            settings = SLTTrainConfig(steps=3, batch=2, lr=3e-3, warmup=1, log_every=1)
            result = train_slt(small_config(), records, vae, run_dir, settings,
                               cache_dir=Path(run_dir).parent / "cache", progress=False)
    torch.save(result.model.state_dict(), Path(run_dir) / f"rank{rank}.weights")
    (Path(run_dir) / f"rank{rank}.warnings").write_text("".join(f"{w.message}\n" for w in caught))
    torch.distributed.destroy_process_group()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["pvae", "slt"])
def test_two_gloo_processes_end_with_identical_weights(kind, records, tmp_path):
    # Each rank trains on its own shard of every batch (the SLT also on its own masks), so the two ranks end equal
    # only if their gradients were averaged.
    run_dir, vae = tmp_path / "ddp", None
    if kind == "slt":
        train_vae(small_config(), records, tmp_path / "vae", vae_settings(steps=1), progress=False)
        vae = str(tmp_path / "vae" / "pvae.pt")
    context = mp.start_processes(_ddp_worker, args=(free_port(), str(run_dir), records, vae),
                                 nprocs=2, join=False, start_method="spawn")
    join_or_fail(context, "the two training processes")
    a = torch.load(run_dir / "rank0.weights", weights_only=True)
    b = torch.load(run_dir / "rank1.weights", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    shipped = weights(run_dir / f"{kind}.pt", kind)
    assert all(torch.equal(shipped[k], a[k]) for k in a)
    assert len(LossLog.read(run_dir / "log.csv")) == 3


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    (tmp_path / "junk.pt").write_text("junk")
    assert cli_main(["train", "slt", "--vae", str(tmp_path / "junk.pt")]) == 2
    assert cli_main(["train", "vae", "--data", str(tmp_path / "missing")]) == 2
    assert cli_main(["train", "vae", "--preset", "huge"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("poclab: error: ") for line in lines)
    assert "truncated or not a torch file" in lines[0] and "does not exist" in lines[1] and "huge" in lines[2]
    # numbers checked before any work (and before torch sees them); 0 is no longer taken for "the preset's"
    for flag, value in (("--threads", "-1"), ("--lr", "0"), ("--lr", "-1e-3"), ("--stop-at", "0"),
                        ("--max-minutes", "-5"), ("--surface-tiles", "-1")):
        assert cli_main(["train", "vae", "--data", str(tmp_path / "missing"), f"{flag}={value}"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"poclab: error: {flag} must be"), (flag, lines)



def test_export_never_writes_over_a_runs_checkpoint_and_weights_only_are_not_resumed(records, tmp_path, capsys):
    config, cache = small_config(), tmp_path / "cache"
    train_vae(config, records, tmp_path / "cut", vae_settings(stop_at=2), cache_dir=cache, progress=False)
    checkpoint = tmp_path / "cut" / "checkpoint.pt"
    before = checkpoint.read_bytes()
    assert cli_main(["export", str(checkpoint), "-o", str(tmp_path / "cut.pt")]) == 0
    capsys.readouterr()
    (tmp_path / "logged").mkdir()
    (tmp_path / "logged" / "log.csv").write_text("step,lr,loss\n")  # a run directory without its checkpoint yet
    refused = [
        (str(checkpoint), str(checkpoint), "is the checkpoint being exported"),
        (str(checkpoint), str(tmp_path / "cut" / ".." / "cut" / "checkpoint.pt"), "is the checkpoint being exported"),
        (str(tmp_path / "cut.pt"), str(checkpoint), "resumable checkpoint of a run"),
        (str(checkpoint), str(tmp_path / "logged" / "checkpoint.pt"), "resumable checkpoint of a run"),
        (str(checkpoint), str(tmp_path), "is a directory; give a file name"),
        (str(checkpoint), str(tmp_path / "typo" / "cut.pt"), "directory " + str(tmp_path / "typo") + " does not exist"),
        (str(checkpoint), str(tmp_path / "cut.npz"), "give a name ending in .pt, e.g. -o " + str(tmp_path / "cut.pt")),
        (str(checkpoint), str(tmp_path / "weights"), "give a name ending in .pt"),
    ]
    for source, out, message in refused:
        assert cli_main(["export", source, "-o", out]) == 2, out
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("poclab: error: ") and message in lines[0], (out, lines)
    assert checkpoint.read_bytes() == before and not (tmp_path / "logged" / "checkpoint.pt").exists()
    assert not (tmp_path / "typo").exists()
    # weights alone in place of the checkpoint (what an export over it used to leave): a resume refuses them
    # instead of going on with a fresh optimizer
    checkpoint.write_bytes((tmp_path / "cut.pt").read_bytes())
    with pytest.raises(CheckpointError, match=r"holds weights only \(e\.g\. written by poclab export\); it cannot "
                                              r"be resumed exactly: .*another --out"):
        train_vae(config, records, tmp_path / "cut", vae_settings(), cache_dir=cache, resume=True, progress=False)
    assert len(LossLog.read(tmp_path / "cut" / "log.csv")) == 2  # the two steps before the stop, no more


@pytest.fixture()
def no_data_set(monkeypatch, tmp_path):
    """The CLI's data sets replaced by a failure: a command that gets to them has done its checks too late."""
    def too_late(*args, **kwargs):
        raise AssertionError("the data set was loaded before the run directory was checked")

    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("poclab.cli.train_cmd.embedded_dataset", too_late)
    monkeypatch.setattr("poclab.cli.train_cmd.data_root", too_late)


def test_cli_checks_the_run_directory_before_the_data_set(no_data_set, tmp_path, capsys):
    from poclab.models.checkpoint import build_model, save_checkpoint
    from poclab.models.config import ModelConfig

    tiny = ModelConfig.preset("tiny")
    for kind, name in (("pvae", "vae"), ("slt", "slt")):
        model = build_model(kind, tiny)
        optimizer = torch.optim.AdamW(model.parameters())
        save_checkpoint(tmp_path / name / "checkpoint.pt", model, tiny, kind, 3, optimizer.state_dict(), {})
    calls = [
        (["train", "vae", "--out", str(tmp_path / "vae"), "--resume", "--preset", "paper"], "another configuration"),
        (["train", "vae", "--out", str(tmp_path / "vae")], "already holds a run"),
        (["train", "vae", "--out", str(tmp_path / "none"), "--resume"], "nothing to resume"),
        (["train", "vae", "--out", str(tmp_path / "slt"), "--resume"], "is a slt run, not a pvae one"),
        (["train", "slt", "--out", str(tmp_path / "slt")], "already holds a run"),
        (["train", "slt", "--out", str(tmp_path / "none"), "--resume"], "nothing to resume"),
        (["train", "slt", "--out", str(tmp_path / "x"), "--init", str(tmp_path / "vae" / "checkpoint.pt")],
         "pvae checkpoint"),
    ]
    for argv, message in calls:
        assert cli_main([*argv, "--threads", "1", "--quiet"]) == 2, argv
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("poclab: error: ") and message in lines[0], (argv, lines)
    assert not (tmp_path / "none").exists() and not (tmp_path / "x").exists()


def test_cli_quiet_hides_the_data_set_build_and_its_estimate_fits_the_resolution(monkeypatch, tmp_path, capsys):
    import poclab.data.dataset as dataset
    from poclab.errors import DatasetError

    builds = []

    def build(**kwargs):  # stands in for the 128^3 build (hours), then stops the command
        builds.append(kwargs)
        raise DatasetError("stopped by the test")

    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(dataset, "dataset_ready", lambda **kwargs: False)
    monkeypatch.setattr(dataset, "ensure_dataset", build)
    for quiet in (True, False):
        argv = ["train", "vae", "--preset", "paper", "--out", str(tmp_path / "run"), "--threads", "1"]
        assert cli_main(argv + (["--quiet"] if quiet else [])) == 2
        notice, error = capsys.readouterr().err.strip().splitlines()
        assert f"({dataset.DEFAULT_COUNT} shapes at 128^3)" in notice
        assert "about 2 hours on 2 cores" in notice and "64^3" not in notice
        assert error == "poclab: error: stopped by the test"
    assert builds == [dict(resolution=128, progress=False), dict(resolution=128, progress=True)]


def test_refinement_errors_of_train_slt_name_its_settings(no_data_set, capsys):
    for name, value in (("refine_steps", "0"), ("refine_lr", "0"), ("refine_noise", "-1")):
        assert cli_main(["train", "slt", "--targets", "refined", "--set", f"{name}={value}", "--threads", "1"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("poclab: error: "), lines
        assert f"e.g. --set {name}=" in lines[0] and " --steps" not in lines[0], lines


def test_set_parses_each_setting_as_its_type_and_refuses_what_it_cannot_use(no_data_set, capsys):
    from poclab.cli.train_cmd import parse_settings

    values = parse_settings(["warmup=7", "betas=0.8,0.9", "sdf_tiles=3", "random_mask_ratio=0.25"], SLTTrainConfig)
    assert values == dict(warmup=7, betas=(0.8, 0.9), sdf_tiles=3, random_mask_ratio=0.25)
    assert type(values["warmup"]) is int and type(values["random_mask_ratio"]) is float
    refused = [
        (["--set", "lr=1"], "--set lr has a flag of its own; use --lr"),
        (["--set", "warmup=soon"], "--set warmup=soon: the value must be int"),
        (["--set", "nonsense=1"], "give NAME=VALUE with NAME one of: "),
        (["--set", "checkpoint_every=0"], "--set checkpoint_every must be positive"),
        (["--set", "random_mask_ratio=2"], "random_mask_ratio must lie in [0, 1]"),
        (["--set", "help"], "--set takes NAME=VALUE with NAME one of: betas, checkpoint_every"),
    ]
    for flags, says in refused:
        assert cli_main(["train", "slt", *flags, "--threads", "1", "--quiet"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and says in lines[0], (flags, lines)


def test_train_slt_refuses_flags_of_parts_it_does_not_run(no_data_set, capsys):
    refused = [
        (["--set", "refine_steps=3"], "--set refine_steps sets up SLT-AD's refined targets", "add --targets refined"),
        (["--set", "refine_lr=1e-3", "--set", "refine_noise=0"], "--set refine_lr, refine_noise sets up", "drop it"),
        (["--set", "sdf_tiles=8"], "--set sdf_tiles sets up the decoded-SDF loss", "add --sdf-loss-weight W"),
        (["--set", "sdf_inside_weight=10", "--sdf-loss-weight", "0"], "--set sdf_inside_weight sets up", "drop it"),
    ]
    for flags, says, fix in refused:
        assert cli_main(["train", "slt", *flags, "--threads", "1", "--quiet"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and says in lines[0] and fix in lines[0], (flags, lines)


@pytest.mark.parametrize("logs, line", [
    ({}, "stopped at step 2; to continue, rerun the same command with --resume"),
    ({"loss": 0.25, "l1": 0.125},
     "stopped at step 2 (loss 0.25, l1 0.125); to continue, rerun the same command with --resume"),
])
def test_report_of_a_stopped_run_shows_losses_only_when_there_are_some(logs, line, capsys, monkeypatch):
    from types import SimpleNamespace

    from poclab.cli.train_cmd import _report

    monkeypatch.delenv("RANK", raising=False)
    _report(Path("r_resumed"), SimpleNamespace(step=2, finished=False, last_logs=logs), "pvae")
    assert capsys.readouterr().out.strip() == line


def test_a_run_that_cannot_start_says_why_and_leaves_no_directory(records, tmp_path):
    from poclab.errors import DatasetError

    for name, start in (("vae", lambda out: train_vae(small_config(), [], out, vae_settings(steps=1), progress=False)),
                        ("slt", lambda out: train_slt(small_config(), [], tmp_path / "absent.pt", out,
                                                      SLTTrainConfig(steps=1), progress=False))):
        out = tmp_path / name
        with pytest.raises(DatasetError, match="train split holds no shapes; build one that has some"):
            start(out)
        assert not out.exists()
    a_file = tmp_path / "box.obj"
    a_file.write_text("not a run")
    with pytest.raises(CheckpointError, match="--out .*box.obj is a file, not a run directory"):
        train_vae(small_config(), records, a_file, vae_settings(steps=1), progress=False)


def test_cli_resume_keeps_the_runs_own_steps_and_says_when_they_change(tmp_path, capsys):
    from poclab.data.dataset import build_dataset

    root = build_dataset(tmp_path / "ds", count=2, resolution=64, categories=("vase", "mug"), splits=(1.0, 0.0, 0.0),
                         progress=False)
    argv = ["train", "vae", "--data", str(root), "--out", str(tmp_path / "run"), "--batch", "2",
            "--surface-tiles", "2", "--threads", "1", "--quiet"]
    assert cli_main([*argv, "--steps", "3", "--stop-at", "1"]) == 0
    assert "stopped at step 1" in capsys.readouterr().out.replace("\n", " ")
    assert cli_main([*argv, "--resume", "--steps", "3", "--stop-at", "1"]) == 0  # already there: nothing to do
    assert "without --stop-at (or with a later one)" in capsys.readouterr().out
    assert cli_main([*argv, "--resume", "--steps", "4", "--stop-at", "2"]) == 0  # a longer run, on purpose
    captured = capsys.readouterr()
    assert "scheduled for 3 steps and now goes to 4" in captured.err and "stopped at step 2" in captured.out
    assert cli_main([*argv, "--resume"]) == 0  # no --steps: the run's own 4, not the default 20000
    captured = capsys.readouterr()
    assert captured.out.startswith("trained pvae: 4 steps") and "scheduled" not in captured.err
    assert read_checkpoint(tmp_path / "run" / "pvae.pt")["extra"]["train"]["steps"] == 4
