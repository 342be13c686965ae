"""Training the P-VAE on a tile bank (SPEC section 5), one process or many (torchrun).

The loss is the L1 error of clamped tile SDFs weighted toward the surface, plus ``kl_weight`` times the KL term::

    w = 1 + surface_weight * exp(-|target| / (surface_band / p))        (target in tile units, a voxel is 1/p)

Clamping (``PVAEConfig.clamp``, a few voxels) leaves the far field a constant; the weight spends the remaining
capacity on the voxels that decide where marching cubes puts the surface. Tiles that hold no surface within the clamp
are drawn ``far_weight`` times as often as the others (they only have to come out as one constant sign).

A run directory holds ``checkpoint.pt`` (model + optimizer, written every ``checkpoint_every`` steps and when
``max_minutes`` runs out), ``log.csv`` (step index, lr, loss, l1, kl: :class:`~poclab.pipelines.engine.LossLog`),
``val.csv`` (reconstruction IoU / F1 of a few validation shapes at every checkpoint, by completed steps) and,
once all steps are done, ``pvae.pt`` (weights only, the file to ship). Ctrl-C also writes a checkpoint first.
"""

from __future__ import annotations

import csv
import os
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from poclab.errors import DatasetError
from poclab.geometry.metrics import MetricConfig, compute_metrics, iou
from poclab.models.config import ModelConfig
from poclab.models.grid_codes import reconstruct_grid
from poclab.models.pvae import PVAE, pvae_loss
from poclab.pipelines.engine import Distributed, LoopConfig, LoopResult, LossLog, run_loop, step_batches
from poclab.pipelines.run_dir import NO_TRAINING_SHAPES, RunDir
from poclab.pipelines.shape_input import surface_mesh
from poclab.pipelines.cache_keys import dataset_fingerprint
from poclab.pipelines.tile_bank import TileBank, TileBankConfig, build_tile_bank, shape_mesh


@dataclass(frozen=True)
class VAETrainConfig:
    """Settings of a P-VAE run. ``batch`` and ``lr`` default to the preset's ``vae.batch_size`` and ``vae.lr``."""

    steps: int = 20_000
    batch: int | None = None
    lr: float | None = None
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
    # The P-VAE's weights and batches in the channels-last layout (as PVAE.for_inference): about 1.4x faster on
    # a CPU, the same function to float32 rounding, but not the same bits as the default layout's run.
    channels_last: bool = False


def surface_weights(target: torch.Tensor, tile_size: int, strength: float, band_voxels: float) -> torch.Tensor:
    """Per-voxel loss weights ``1 + strength * exp(-|target| / band)``, ``band`` in voxels (1 voxel = 1/p)."""
    return 1.0 + strength * torch.exp(-target.abs() * (tile_size / band_voxels))


def reconstruction_scores(model: PVAE, records: Sequence, config: ModelConfig, points: int = 20_000) -> dict:
    """Mean reconstruction IoU and F1 over ``records`` (P-VAE in eval mode; F1 on ``points`` surface samples).

    A progress signal during training: 20k points keep it cheap but bias F1 low by the sample spacing (a shape
    against itself scores about 0.90), so compare it across steps, not with the evaluation's F1 at 100k points.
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
    ``log.csv`` as it is written (a live loss plot, :class:`poclab.widgets.training_plot.LossPlot`).
    """
    if len(train_records) == 0:  # before the run directory is made: a failed start leaves nothing behind
        raise DatasetError(NO_TRAINING_SHAPES)
    train = _resolved(train, model_config)
    dist = Distributed.from_env()
    fingerprint = dataset_fingerprint(train_records)  # hashes every shape: once, for the checkpoint and the bank
    extra = {"train_shapes": len(train_records), "train_data_sha256": fingerprint}
    run = RunDir(run_dir, "pvae", model_config, _recorded_settings(train), resume, extra=extra)
    bank_config = TileBankConfig(
        model_config.tile_size, model_config.resolution, train.surface_tiles, seed=train.seed
    )
    cache = Path(cache_dir) if cache_dir is not None else run.path / "cache"
    if dist.is_main:
        build_tile_bank(train_records, bank_config, cache, progress=progress, fingerprint=fingerprint)
    dist.barrier()
    bank: TileBank = build_tile_bank(train_records, bank_config, cache, progress=False, fingerprint=fingerprint)

    torch.manual_seed(train.seed)  # the initial weights
    layout = torch.channels_last_3d if train.channels_last else torch.contiguous_format
    model = PVAE(model_config.vae).to(dist.device, memory_format=layout)  # the batches below follow the same
    optimizer = torch.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=0.0)
    start = run.restore(model, optimizer)

    vae_config = model_config.vae
    weights = bank.sampling_weights(vae_config.clamp, train.far_weight)
    batches = step_batches(len(bank), train.batch, train.seed, start, dist, weights)

    def loss_fn(module: torch.nn.Module, step: int, indices: np.ndarray):
        x = torch.from_numpy(bank.batch(indices)).to(dist.device, memory_format=layout)  # [b, 1, p, p, p]
        target = model.clip(x)
        recon, posterior = module(x)
        w = surface_weights(target, vae_config.tile_size, train.surface_weight, train.surface_band)
        loss, logs = pvae_loss(recon, target, posterior, vae_config.kl_weight, weights=w)
        return loss, {"l1": logs["l1"], "kl": logs["kl"]}

    val = list(val_records)[: train.val_shapes]

    def save(step: int, finished: bool) -> None:
        run.save(model, optimizer, step, finished)
        if val:
            scores = reconstruction_scores(model, val, model_config)
            _append_row(run.path / "val.csv", {"step": step, **scores})

    loop = LoopConfig.from_settings(train)
    log = LossLog(run.path / "log.csv", resume_step=start) if dist.is_main else None
    with warnings.catch_warnings():
        if train.channels_last:
            # The last conv's weight, [1, C, 1, 1, 1], is in both layouts at once; under DDP its gradient comes back
            # with other strides than the weight's, and torch warns once that it copies those C numbers.
            warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
        return run_loop(
            model, optimizer, loop, batches, loss_fn, save, log, dist, start, desc="train pvae", progress=progress,
            on_log=on_log,
        )


def check_run(
    model_config: ModelConfig, run_dir: str | os.PathLike, train: VAETrainConfig = VAETrainConfig(),
    resume: bool = False,
) -> None:
    """The checks :func:`train_vae` makes of ``run_dir`` (a run to resume or none, the same preset and settings),
    without the data set: call it before loading one, which can take far longer than the mistake takes to fix.

    Raises:
        CheckpointError: as :class:`~poclab.pipelines.run_dir.RunDir` (the training shapes are compared later).
    """
    RunDir(run_dir, "pvae", model_config, _recorded_settings(_resolved(train, model_config)), resume, create=False)


def _recorded_settings(train: VAETrainConfig) -> dict:
    """The settings a run's checkpoint records (and a resume compares); the default layout is left out, so that
    runs saved before ``channels_last`` existed still resume."""
    settings = asdict(train)
    if not train.channels_last:
        del settings["channels_last"]
    return settings


def _resolved(train: VAETrainConfig, model_config: ModelConfig) -> VAETrainConfig:
    """``train`` with the preset's batch size and learning rate where it leaves them to the preset."""
    return replace(train, batch=train.batch or model_config.vae.batch_size,
                   lr=model_config.vae.lr if train.lr is None else train.lr)


def _append_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
