"""Training the P-VAE on a tile bank (paper section 3.1, appendix E.1), one process or many (torchrun).

The loss is the L1 error of clamped tile SDFs weighted toward the surface, plus ``kl_weight`` times the KL term::

    w = 1 + surface_weight * exp(-|target| / (surface_band / p))        (target in tile units, a voxel is 1/p)

Clamping (``PVAEConfig.clamp``, a few voxels) leaves the far field a constant; the weight spends the remaining
capacity on the voxels that decide where marching cubes puts the surface. Tiles that hold no surface within the clamp
are drawn ``far_weight`` times as often as the others (they only have to come out as one constant sign).

A run directory holds ``checkpoint.pt`` (model + optimizer, written every ``checkpoint_every`` steps and when
``max_minutes`` runs out), ``log.csv`` (step index, lr, loss, l1, kl: :class:`~poclab.train.engine.LossLog`),
``val.csv`` (reconstruction IoU / F1 of a few validation shapes at every checkpoint, by completed steps) and,
once all steps are done, ``pvae.pt`` (weights only, the file to ship). Ctrl-C also writes a checkpoint first.
"""

from __future__ import annotations

import csv
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from poclab.errors import CheckpointError, ConfigError, DatasetError
from poclab.geometry.metrics import MetricConfig, compute_metrics, iou
from poclab.models.checkpoint import file_sha256, load_checkpoint
from poclab.models.config import ModelConfig
from poclab.models.grid_codes import reconstruct_grid
from poclab.models.pvae import PVAE, pvae_loss
from poclab.train.engine import (
    Distributed, LoopConfig, LoopResult, LossLog, run_loop, step_batches, with_preset_defaults,
)
from poclab.train.run_dir import NO_TRAINING_SHAPES, RunDir
from poclab.complete.shape_input import surface_mesh
from poclab.train.cache_keys import dataset_fingerprint
from poclab.train.tile_bank import TileBank, TileBankConfig, build_tile_bank, shape_mesh


# Per preset, the settings a VAETrainConfig leaves to the preset (None): the paper's batch and learning rate
# (appendix E.1), the KL weight of the authors' code (the paper states none) and, for tiny, a smaller batch for two
# CPU cores.
PRESET_DEFAULTS = {
    "paper": dict(batch=128, lr=1e-4, kl_weight=1e-6),
    "tiny": dict(batch=64, lr=1e-4, kl_weight=1e-6),
}


@dataclass(frozen=True)
class VAETrainConfig:
    """Settings of a P-VAE run; ``None`` takes the preset's value (:data:`PRESET_DEFAULTS`; the paper's for a
    configuration that is no preset). ``kl_weight`` 0 trains a plain autoencoder. ``init`` starts the weights from
    another P-VAE checkpoint of the same preset and architecture instead of from ``seed`` (fine-tuning, e.g. with
    another KL weight); the optimizer and the schedule start afresh."""

    steps: int = 20_000
    batch: int | None = None
    lr: float | None = None
    kl_weight: float | None = None
    seed: int = 0
    warmup: int = 200
    surface_tiles: int = 64
    surface_weight: float = 4.0
    surface_band: float = 1.0  # voxels
    far_weight: float = 0.1
    log_every: int = 10
    checkpoint_every: int = 500
    max_minutes: float | None = None
    stop_at: int | None = None
    val_shapes: int = 4
    init: str | None = None

    def __post_init__(self) -> None:
        if self.kl_weight is not None and not self.kl_weight >= 0:
            raise ConfigError(f"kl_weight (--kl-weight) must be >= 0, got {self.kl_weight}")


def surface_weights(target: torch.Tensor, tile_size: int, strength: float, band_voxels: float) -> torch.Tensor:
    """Per-voxel loss weights ``1 + strength * exp(-|target| / band)``, ``band`` in voxels (1 voxel = 1/p)."""
    return 1.0 + strength * torch.exp(-target.abs() * (tile_size / band_voxels))


def reconstruction_scores(model: PVAE, records: Sequence, config: ModelConfig, points: int = 20_000) -> dict:
    """Mean reconstruction IoU and F1 over ``records`` (P-VAE in eval mode; F1 on ``points`` surface samples).

    A progress signal during training: 20k points keep it cheap but bias F1 low by the sample spacing, even for a
    shape scored against itself (``docs/metrics.md``), so compare it across steps, not with the evaluation's F1 at
    100k points.
    """
    ious, f1s = [], []
    for record in records:
        recon = reconstruct_grid(model, record.sdf, config.resolution)
        ious.append(iou(recon, record.sdf))
        # An empty reconstruction scores the worst values (F1 = 0), see compute_metrics.
        scores = compute_metrics(surface_mesh(recon), shape_mesh(record), config=MetricConfig(points=points, seed=0))
        f1s.append(float(scores["f1"]))
    return {"iou": float(np.mean(ious)), "f1": float(np.mean(f1s))}


def train_vae(
    model_config: ModelConfig,
    train_records: Sequence,
    run_dir: str | os.PathLike,
    train: VAETrainConfig = VAETrainConfig(),
    val_records: Sequence = (),
    cache_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    on_log: Callable[[dict[str, float]], None] | None = None,
) -> LoopResult:
    """Train a P-VAE of ``model_config`` on tiles of ``train_records``; returns how the run ended.

    Records need ``id``, ``sdf`` (N, N, N) and ``vertices``/``faces`` in cube coordinates. The tile bank is cached in
    ``cache_dir`` (default: ``<run_dir>/cache``). With ``resume`` the run continues from ``run_dir/checkpoint.pt``
    and replays exactly what an uninterrupted run would have done. ``on_log(row)`` receives every row of
    ``log.csv`` as it is written (a live loss plot, :class:`poclab.widgets.plots.training_plot.LossPlot`).
    """
    if len(train_records) == 0:  # before the run directory is made: a failed start leaves nothing behind
        raise DatasetError(NO_TRAINING_SHAPES)
    train = _resolved(train, model_config)
    dist = Distributed.from_env()
    fingerprint = dataset_fingerprint(train_records)  # hashes every shape: once, for the checkpoint and the bank
    extra = {"train_shapes": len(train_records), "train_data_sha256": fingerprint}
    start_from = None
    if train.init is not None:  # loaded now, before the tile bank (minutes), so that a bad file fails first
        start_from = initial_pvae(train.init, model_config)
        extra["init_sha256"] = file_sha256(train.init)
    run = RunDir(run_dir, "pvae", model_config, asdict(train), resume, extra=extra,
                 defaults=asdict(_resolved(VAETrainConfig(), model_config)))
    bank_config = TileBankConfig(
        model_config.tile_size, model_config.resolution, train.surface_tiles, seed=train.seed
    )
    cache = Path(cache_dir) if cache_dir is not None else run.path / "cache"
    if dist.is_main:
        build_tile_bank(train_records, bank_config, cache, progress=progress, fingerprint=fingerprint)
    dist.barrier()
    bank: TileBank = build_tile_bank(train_records, bank_config, cache, progress=False, fingerprint=fingerprint)

    torch.manual_seed(train.seed)  # the initial weights
    model = PVAE(model_config.vae)
    if start_from is not None:
        model.load_state_dict(start_from.state_dict())
    model = model.to(dist.device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=0.0)
    start = run.restore(model, optimizer)

    vae_config = model_config.vae
    weights = bank.sampling_weights(vae_config.clamp, train.far_weight)
    batches = step_batches(len(bank), train.batch, train.seed, start, dist, weights)

    def loss_fn(module: torch.nn.Module, step: int, indices: np.ndarray):
        x = torch.from_numpy(bank.batch(indices)).to(dist.device)  # [b, 1, p, p, p]
        target = model.clip(x)
        recon, posterior = module(x)
        w = surface_weights(target, vae_config.tile_size, train.surface_weight, train.surface_band)
        loss, logs = pvae_loss(recon, target, posterior, train.kl_weight, weights=w)
        return loss, {"l1": logs["l1"], "kl": logs["kl"]}

    val = list(val_records)[: train.val_shapes]

    def save(step: int, finished: bool) -> None:
        run.save(model, optimizer, step, finished)
        if val:
            scores = reconstruction_scores(model, val, model_config)
            _append_row(run.path / "val.csv", {"step": step, **scores})

    loop = LoopConfig.from_settings(train)
    log = LossLog(run.path / "log.csv", resume_step=start) if dist.is_main else None
    return run_loop(
        model, optimizer, loop, batches, loss_fn, save, log, dist, start, desc="train pvae", progress=progress,
        on_log=on_log,
    )


def initial_pvae(path: str | os.PathLike, model_config: ModelConfig) -> PVAE:
    """The P-VAE of checkpoint ``path`` as the start of a run of ``model_config``.

    Raises:
        CheckpointError: not a P-VAE of this preset and resolution, or one of another architecture.
    """
    start_from = load_checkpoint(path, "pvae", expect_preset=model_config.name,
                                 expect_resolution=model_config.resolution)
    ours, theirs = asdict(model_config.vae), asdict(start_from.config.vae)
    if theirs != ours:
        diff = ", ".join(f"{k} {theirs[k]} (preset: {ours[k]})" for k in ours if theirs[k] != ours[k])
        raise CheckpointError(f"{path} is a P-VAE of another architecture than preset {model_config.name!r}'s "
                              f"({diff}); --init needs one of the same architecture")
    return start_from.model


def check_run(
    model_config: ModelConfig, run_dir: str | os.PathLike, train: VAETrainConfig = VAETrainConfig(),
    resume: bool = False,
) -> None:
    """The checks :func:`train_vae` makes of ``run_dir`` (a run to resume or none, the same preset and settings),
    without the data set: call it before loading one, which can take far longer than the mistake takes to fix.

    Raises:
        CheckpointError: as :class:`~poclab.train.run_dir.RunDir` (the training shapes are compared later).
    """
    if train.init is not None:
        initial_pvae(train.init, model_config)
    RunDir(run_dir, "pvae", model_config, asdict(_resolved(train, model_config)), resume, create=False,
           defaults=asdict(_resolved(VAETrainConfig(), model_config)))


def _resolved(train: VAETrainConfig, model_config: ModelConfig) -> VAETrainConfig:
    """``train`` with the preset's values where it leaves them to the preset."""
    return with_preset_defaults(train, PRESET_DEFAULTS, model_config.name)


def _append_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def recorded_kl_weight(path: str | os.PathLike) -> float:
    """The KL weight the P-VAE checkpoint at ``path`` was trained with: its recorded training settings, or for a
    file written before they held it (the shipped tiny P-VAEs), the model config it was saved with."""
    from poclab.models.checkpoint import read_checkpoint

    payload = read_checkpoint(path, mmap=True)
    recorded = payload.get("extra", {}).get("train", {}).get("kl_weight")
    if recorded is None:
        recorded = payload["config"]["vae"].get("kl_weight", PRESET_DEFAULTS["paper"]["kl_weight"])
    return float(recorded)
