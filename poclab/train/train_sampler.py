"""Training the flow sampler (:mod:`poclab.models.sampler`) on cached P-VAE means of complete shapes.

The data, the masks and the loop are the SLT's (:mod:`poclab.train.train_slt`): every example is one shape's T
tokens with a mask from :func:`~poclab.train.train_slt.training_masks`; the P-VAE is frozen and never run, its
means come from the latent cache. What differs is the loss: every example also draws a flow time t ~ U(0, 1) and
standard-normal noise (seeded by step, rank and position like the masks), and
:func:`~poclab.models.sampler.flow_matching_loss` scores the predicted clean tokens at the unknown positions.

The weights start from a trained SLT (``init``; by default the shipped one), so that the untrained sampler predicts
that SLT's mean; the noise scale is the RMS of the training tokens, computed once and saved with the weights.
``init`` may instead be a sampler checkpoint, whose weights and noise scale a fine-tuning run goes on from.

With ``sdf_weight`` > 0 the loss gains the SLT trainer's decoded-SDF term
(:class:`~poclab.train.train_slt.DecodedSDFTerm`), here on the predicted clean tokens x1_hat: at every flow time the
prediction is decoded and compared with the shape's SDF. The latent loss alone lets a thin wall fade where the
state still leaves it uncertain; the decoded SDF sees every voxel of it.

The run directory is laid out as the SLT's (``checkpoint.pt``, ``log.csv``, ``memory.csv`` and, when done,
``sampler.pt``); its ``extra`` records the SHA-256 of the P-VAE and of the checkpoint the weights started from.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from poclab.errors import CheckpointError, DatasetError
from poclab.models.checkpoint import default_checkpoint, file_sha256, load_checkpoint, read_checkpoint
from poclab.models.config import ModelConfig
from poclab.models.sampler import FlowSampler, flow_matching_loss
from poclab.train.cache_keys import dataset_fingerprint
from poclab.train.engine import (
    Distributed, LoopConfig, LoopResult, LossLog, run_loop, step_batches, step_seed, with_preset_defaults,
)
from poclab.train.latent_cache import build_latent_cache, read_only
from poclab.train.run_dir import NO_TRAINING_SHAPES, RunDir
from poclab.train.train_slt import DecodedSDFTerm, TokenTrainSettings, batch_rows, initial_slt, training_masks

PRESET_DEFAULTS = {
    "paper": dict(steps=40_000, batch=64, lr=1e-5, warmup=1000),
    "tiny": dict(steps=3000, batch=32, lr=1e-4, warmup=100),
}


@dataclass(frozen=True)
class SamplerTrainConfig(TokenTrainSettings):
    """Settings of a sampler run: the SLT trainer's shared ones (:class:`~poclab.train.train_slt.TokenTrainSettings`);
    ``None`` takes the preset's value (:data:`PRESET_DEFAULTS`). ``init`` is the SLT or sampler checkpoint the
    weights start from (None: the shipped tiny SLT)."""

    checkpoint_every: int = 250


def token_rms(latents: np.ndarray, chunk: int = 256) -> float:
    """Root mean square of every number of a (memory-mapped) [S, T, D] cache, read ``chunk`` shapes at a time."""
    total = sum(float(np.square(latents[i : i + chunk], dtype=np.float64).sum()) for i in range(0, len(latents), chunk))
    return float(np.sqrt(total / latents.size))


def flow_draws(batch: int, seed: int, step: int, rank: int, shape: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(noise [batch, T, D], t [batch]) of one step on one rank, reproducible from (seed, step, rank) and apart from
    the masks' stream."""
    generator = torch.Generator().manual_seed(step_seed(seed, step, rank) ^ 0x5A5A5A5A)
    t = torch.rand(batch, generator=generator)
    noise = torch.randn((batch, *shape), generator=generator)
    return noise, t


def train_sampler(
    model_config: ModelConfig,
    train_records: Sequence,
    vae_checkpoint: str | os.PathLike,
    run_dir: str | os.PathLike,
    train: SamplerTrainConfig = SamplerTrainConfig(),
    cache_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    on_log: Callable[[dict[str, float]], None] | None = None,
) -> LoopResult:
    """Train a flow sampler of ``model_config`` on latents of ``train_records`` encoded by ``vae_checkpoint``."""
    if len(train_records) == 0:
        raise DatasetError(NO_TRAINING_SHAPES)
    train = resolved(train, model_config)
    init = Path(train.init) if train.init is not None else default_checkpoint("slt")
    dist = Distributed.from_env()
    fingerprint = dataset_fingerprint(train_records)
    extra = {**run_inputs(vae_checkpoint, init), "train_shapes": len(train_records), "train_data_sha256": fingerprint}
    run = RunDir(run_dir, "sampler", model_config, asdict(train), resume, extra=extra,
                 defaults=asdict(resolved(SamplerTrainConfig(), model_config)))
    cache = Path(cache_dir) if cache_dir is not None else run.path / "cache"
    latents = read_only(build_latent_cache(train_records, vae_checkpoint, model_config, cache, progress,
                                           None, fingerprint, dist))  # [S, T, D], memory-mapped

    torch.manual_seed(train.seed)
    model, init_kind = initial_sampler(init, model_config)
    if init_kind == "slt":  # a new sampler: its noise scale is the training tokens' RMS
        model.noise_scale.fill_(token_rms(latents))
    model = model.to(dist.device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train.lr, betas=train.betas, weight_decay=train.weight_decay)
    start = run.restore(model, optimizer)
    batches = step_batches(len(latents), train.batch, train.seed, start, dist)
    token_shape = (model_config.n_tokens, model_config.slt.token_dim)
    sdf_term = DecodedSDFTerm.setup(train, model_config, train_records, vae_checkpoint, cache, fingerprint, dist,
                                    progress)

    def loss_fn(module: torch.nn.Module, step: int, indices: np.ndarray):
        tokens = batch_rows(latents, indices).to(dist.device)  # [b, T, D]
        mask = training_masks(len(indices), model_config.tiles_per_axis, train.random_mask_ratio, train.seed, step,
                              dist.rank)  # [b, T], on the CPU for the SDF term's picks
        noise, t = flow_draws(len(indices), train.seed, step, dist.rank, token_shape)
        loss, x1_hat = flow_matching_loss(module, tokens, mask.to(dist.device), noise.to(dist.device),
                                          t.to(dist.device), model.noise_scale)
        if sdf_term is None:
            return loss, {}
        term = sdf_term(x1_hat, mask, indices, step)
        return loss + train.sdf_weight * term, {"flow": loss.detach().item(), "l1_sdf": term.detach().item()}

    loop = LoopConfig.from_settings(train)
    log = LossLog(run.path / "log.csv", resume_step=start) if dist.is_main else None
    save = lambda step, finished: run.save(model, optimizer, step, finished)  # noqa: E731
    return run_loop(model, optimizer, loop, batches, loss_fn, save, log, dist, start, desc="train sampler",
                    progress=progress, on_log=on_log)


def check_run(model_config: ModelConfig, vae_checkpoint: str | os.PathLike, run_dir: str | os.PathLike,
              train: SamplerTrainConfig = SamplerTrainConfig(), resume: bool = False) -> None:
    """The checks :func:`train_sampler` makes of ``run_dir`` and ``init``, before any data set is loaded."""
    train = resolved(train, model_config)
    init = Path(train.init) if train.init is not None else default_checkpoint("slt")
    with torch.random.fork_rng():
        initial_sampler(init, model_config)
    RunDir(run_dir, "sampler", model_config, asdict(train), resume, extra=run_inputs(vae_checkpoint, init),
           create=False, defaults=asdict(resolved(SamplerTrainConfig(), model_config)))


def initial_sampler(init: Path, model_config: ModelConfig) -> tuple[FlowSampler, str]:
    """(the sampler a run starts from, the kind of ``init``): built from the SLT of ``init`` (its function, new
    inputs at zero; "slt"), or the sampler of ``init`` as it is, noise scale included (fine-tuning; "sampler").

    Raises:
        CheckpointError: ``init`` is missing, of another kind, or of another preset or architecture.
    """
    kind = read_checkpoint(init, mmap=True)["kind"]  # the metadata only; the loader below reads the weights
    if kind not in ("slt", "sampler"):
        raise CheckpointError(f"{init} holds a {kind} checkpoint; --init needs an SLT or a flow sampler checkpoint")
    if kind == "slt":
        return FlowSampler.from_slt(initial_slt(init, model_config)), kind
    loaded = load_checkpoint(init, "sampler", expect_preset=model_config.name,
                             expect_resolution=model_config.resolution)
    if loaded.config.slt.architecture() != model_config.slt.architecture():
        raise CheckpointError(f"{init} is a sampler of another architecture than preset {model_config.name!r}'s; "
                              "--init needs one of the same architecture")
    sampler = FlowSampler(model_config.slt)  # the preset's dropout, the stored weights
    sampler.load_state_dict(loaded.model.float().state_dict())
    return sampler, kind


def resolved(train: SamplerTrainConfig, model_config: ModelConfig) -> SamplerTrainConfig:
    """``train`` with the preset's values where it leaves them to the preset."""
    return with_preset_defaults(train, PRESET_DEFAULTS, model_config.name)


def run_inputs(vae_checkpoint: str | os.PathLike, init: Path) -> dict:
    """What the run learns from besides its shapes: the P-VAE and the SLT it starts from (by SHA-256)."""
    return {"pvae_sha256": file_sha256(vae_checkpoint) if Path(vae_checkpoint).is_file() else None,
            "init_sha256": file_sha256(init) if init.is_file() else None}
