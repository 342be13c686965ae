"""Training the SDF-Latent-Transformer on cached P-VAE means of complete shapes (paper section 3.2, appendix E.3).

Every example is one shape's T tokens with a mask drawn by :func:`~poclab.models.masks.sample_training_mask`
(Random / Octant / Half / Slice, seeded by step, rank and position in the batch); the target is the same tokens, and
the loss is :func:`~poclab.models.slt.slt_loss` (masked and known tokens weighted M/N and (N-M)/N). AdamW, cosine
schedule with warm-up (:class:`SLTTrainConfig`). The P-VAE is frozen and never run during training: its means come
from :mod:`poclab.train.latent_cache`.

With ``targets="refined"`` the run trains **SLT-AD** (paper appendix A.1): the inputs stay the encoder means of the
given tiles (what the SLT sees of a partial shape at completion time), but the targets of every tile, given or not,
are the AutoDecoder-refined codes of the complete shape (:mod:`poclab.complete.refine`), cached beside the means.

With ``sdf_weight`` > 0 the loss gains a term that is not the paper's: for up to ``sdf_tiles`` masked tiles per
shape that hold ground-truth surface, the predicted tokens are decoded by the frozen P-VAE and compared with the
shape's SDF (:mod:`poclab.models.surface_loss`; logged as ``l1_sdf``). The latent L1 leaves thin walls out (it
predicts a compromise that decodes to no surface); this term charges every voxel that should be inside and is not.
Its ground-truth tiles are cached once beside the latents (:mod:`poclab.train.truth_tile_cache`).

Both caches are memory-mapped (the processes of a node share one copy; a step reads its batch's rows), and under
``torchrun`` every rank encodes its share of the shapes (:func:`~poclab.train.latent_cache.build_latent_cache`).

The run directory has ``checkpoint.pt``, ``log.csv`` (step, lr, loss, l1_masked, l1_known), ``memory.csv``
(the peak memory of the training processes, :mod:`poclab.train.engine`) and, when done,
``slt.pt``; its ``extra`` records the SHA-256 of the P-VAE the latents came from and the ``targets``.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from poclab.models.checkpoint import file_sha256, load_checkpoint
from poclab.errors import CheckpointError, ConfigError, DatasetError
from poclab.models.config import ModelConfig
from poclab.models.masks import sample_training_masks, surface_tiles
from poclab.models.slt import SLT, slt_loss
from poclab.train.depth_growth import grow_depth
from poclab.models.surface_loss import decoded_sdf_loss, pick_surface_tiles
from poclab.train.cache_keys import dataset_fingerprint
from poclab.train.engine import (
    Distributed, LoopConfig, LoopResult, LossLog, run_loop, step_batches, step_seed, with_preset_defaults,
)
from poclab.train.latent_cache import build_latent_cache, load_frozen_pvae, read_only, read_rows
from poclab.complete.refine import RefineSettings
from poclab.train.truth_tile_cache import build_truth_tile_cache
from poclab.train.run_dir import NO_TRAINING_SHAPES, RunDir, portable_settings


# Per preset, the settings an SLTTrainConfig leaves to the preset (None): the paper's (appendix E.3) and a schedule
# for two CPU cores (the shipped tiny SLT's own schedule is in the model card).
PRESET_DEFAULTS = {
    "paper": dict(steps=120_000, batch=64, lr=1e-5, warmup=1400),
    "tiny": dict(steps=8000, batch=64, lr=3e-4, warmup=200),
}


@dataclass(frozen=True)
class TokenTrainSettings:
    """The settings that every trainer of a transformer over a shape's tokens has (the SLT's and the flow
    sampler's); ``None`` takes the preset's value. ``random_mask_ratio`` is the probability that the Random strategy
    masks a tile (paper section 3.2); ``init`` is a checkpoint whose weights the run starts from. ``sdf_weight`` > 0
    adds the decoded-SDF term (:class:`DecodedSDFTerm`) with ``sdf_inside_weight`` and ``sdf_tiles``."""

    steps: int | None = None
    batch: int | None = None
    lr: float | None = None
    warmup: int | None = None
    betas: tuple[float, float] = (0.9, 0.99)
    weight_decay: float = 0.05
    random_mask_ratio: float = 0.4
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    max_minutes: float | None = None
    stop_at: int | None = None
    init: str | None = None
    sdf_weight: float = 0.0
    sdf_inside_weight: float = 2.0
    sdf_tiles: int = 4

    def __post_init__(self) -> None:
        if not 0 <= self.random_mask_ratio <= 1:
            raise ConfigError(f"random_mask_ratio must lie in [0, 1], got {self.random_mask_ratio}")
        if not (self.sdf_weight >= 0 and self.sdf_inside_weight >= 0):
            raise ConfigError("the SDF loss weights (--sdf-loss-weight, sdf_inside_weight) must be >= 0, got "
                              f"sdf_weight={self.sdf_weight}, sdf_inside_weight={self.sdf_inside_weight}")
        if self.sdf_tiles <= 0:
            raise ConfigError(f"sdf_tiles must be positive, got {self.sdf_tiles}")


@dataclass(frozen=True)
class SLTTrainConfig(TokenTrainSettings):
    """Settings of an SLT run (:class:`TokenTrainSettings` and these); ``None`` takes the preset's value
    (:data:`PRESET_DEFAULTS`; the paper's for a configuration that is no preset).

    ``targets`` is ``"means"`` (the SLT) or ``"refined"`` (SLT-AD, refined with ``refine``, default
    :class:`RefineSettings`). ``init`` starts the weights from another SLT checkpoint of the same preset instead of
    from ``seed`` (fine-tuning, e.g. on a larger data set); the optimizer and the schedule start afresh. An ``init``
    with fewer layers than the preset, otherwise the same, is grown to the preset's depth by
    :func:`~poclab.train.depth_growth.grow_depth` (its new layers start as the identity). The new checkpoint's
    ``extra`` carries the stages it grew from in ``lineage`` (:func:`training_lineage`).
    """

    targets: str = "means"
    refine: RefineSettings | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.targets not in TARGETS:
            raise ConfigError(f"unknown SLT targets {self.targets!r}; choose one of {', '.join(TARGETS)}")


TARGETS = ("means", "refined")


def training_masks(
    batch: int, tiles_per_axis: int, ratio: float, seed: int, step: int, rank: int
) -> torch.Tensor:
    """[batch, T] bool masks (True = unknown) for one step on one rank, reproducible from (seed, step, rank)."""
    rng = np.random.default_rng(step_seed(seed, step, rank))
    return torch.from_numpy(sample_training_masks(batch, tiles_per_axis, rng, ratio))


def initial_slt(path: str | os.PathLike, model_config: ModelConfig, grow: bool = True) -> SLT:
    """The SLT of checkpoint ``path`` as a start for ``model_config``'s: as it is, or grown to the preset's depth.

    ``grow=False`` only checks it and returns it as stored (fewer layers, perhaps).

    Raises:
        CheckpointError: not an SLT of this preset and resolution, or one of another architecture than the
            preset's other than having fewer layers.
    """
    slt_config = model_config.slt
    start_from = load_checkpoint(path, "slt", expect_preset=model_config.name,
                                 expect_resolution=model_config.resolution)
    ours, theirs = slt_config.architecture(), start_from.config.slt.architecture()
    shallower = theirs["layers"] < ours["layers"] and {**theirs, "layers": ours["layers"]} == ours
    if theirs != ours and not shallower:
        diff = ", ".join(f"{k} {theirs[k]} (preset: {ours[k]})" for k in ours if theirs[k] != ours[k])
        raise CheckpointError(f"{path} is an SLT of another architecture than preset {model_config.name!r}'s "
                              f"({diff}); --init needs one of the same architecture, or one with fewer layers")
    model = start_from.model
    if shallower and grow:
        model = grow_depth(model, slt_config.layers)  # same function, more layers to learn with
    return model


# What a lineage entry keeps of the training record of each stage before this one.
LINEAGE_KEYS = ("train_shapes", "train_data_sha256", "targets", "pvae_sha256", "init_layers", "init_sha256")


def training_lineage(path: str | os.PathLike) -> list[dict]:
    """The training stages behind checkpoint ``path``, oldest first, ending with ``path`` itself.

    Each entry holds the checkpoint's SHA-256, its step, what it learned from (:data:`LINEAGE_KEYS`) and its
    training settings, with the ``--init`` path reduced to its file name (an entry is meant to travel with the
    weights, not to name the trainer's directories). A checkpoint written before lineages were recorded starts
    the list: the stages before it are then known only by its ``init_sha256``.
    """
    ckpt = load_checkpoint(path, "slt")
    entry = {"sha256": file_sha256(path), "step": ckpt.step}
    entry.update({key: ckpt.extra[key] for key in LINEAGE_KEYS if key in ckpt.extra})
    if isinstance(ckpt.extra.get("train"), dict):
        entry["train"] = portable_settings(ckpt.extra["train"])
    return [*ckpt.extra.get("lineage", []), entry]


def train_slt(
    model_config: ModelConfig,
    train_records: Sequence,
    vae_checkpoint: str | os.PathLike,
    run_dir: str | os.PathLike,
    train: SLTTrainConfig = SLTTrainConfig(),
    cache_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    on_log: Callable[[dict[str, float]], None] | None = None,
) -> LoopResult:
    """Train an SLT of ``model_config`` on latents of ``train_records`` encoded by the frozen ``vae_checkpoint``.

    ``on_log(row)`` receives every row of ``log.csv`` as it is written (a live loss plot).
    """
    if len(train_records) == 0:  # before the run directory is made: a failed start leaves nothing behind
        raise DatasetError(NO_TRAINING_SHAPES)
    slt_config = model_config.slt
    train = _resolved(train, model_config)
    dist = Distributed.from_env()
    # What the SLT learned from, so that an evaluation can tell whether its retrieval baseline searches the same.
    fingerprint = dataset_fingerprint(train_records)  # hashes every shape: once, for the checkpoint and the cache
    extra = {**_inputs(vae_checkpoint, train), "train_shapes": len(train_records), "train_data_sha256": fingerprint}
    if train.init is not None:
        # checked now, not after the latent cache (minutes); loaded again below, after the seed, so that the
        # new layers' draws are the ones a rerun of the same command makes (fork_rng leaves the RNG untouched)
        with torch.random.fork_rng():
            extra["init_layers"] = initial_slt(train.init, model_config, grow=False).config.layers
        extra["init_sha256"] = file_sha256(train.init)
        extra["lineage"] = training_lineage(train.init)
    run = RunDir(run_dir, "slt", model_config, asdict(train), resume, extra=extra,
                 defaults=asdict(_resolved(SLTTrainConfig(), model_config)))
    cache = Path(cache_dir) if cache_dir is not None else run.path / "cache"

    def cached(refine: RefineSettings | None) -> np.ndarray:  # every rank encodes its share; memory-mapped
        return build_latent_cache(train_records, vae_checkpoint, model_config, cache, progress, refine,
                                  fingerprint, dist)

    latents = read_only(cached(None))  # [S, T, D], memory-mapped: a step reads its batch's rows (batch_rows)
    targets = latents if train.refine is None else read_only(cached(train.refine))

    torch.manual_seed(train.seed)  # the initial weights
    model = SLT(slt_config)
    if train.init is not None:
        model.load_state_dict(initial_slt(train.init, model_config).state_dict())
    model = model.to(dist.device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train.lr, betas=train.betas, weight_decay=train.weight_decay)
    start = run.restore(model, optimizer)
    batches = step_batches(len(latents), train.batch, train.seed, start, dist)
    # after the weights: loading the decoder draws from torch's generator, which dropout reads from next
    sdf_term = DecodedSDFTerm.setup(train, model_config, train_records, vae_checkpoint, cache, fingerprint, dist,
                                    progress)

    def loss_fn(module: torch.nn.Module, step: int, indices: np.ndarray):
        tokens = batch_rows(latents, indices).to(dist.device)  # [b, T, D]
        mask = training_masks(
            len(indices), model_config.tiles_per_axis, train.random_mask_ratio, train.seed, step, dist.rank
        )  # [b, T]; kept on the CPU for the picks below
        on_device = mask.to(dist.device)
        pred = module(tokens, on_device)  # [b, T, D]
        loss, logs = slt_loss(pred, batch_rows(targets, indices).to(dist.device), on_device)
        logs = {"l1_masked": logs["l1_masked"], "l1_known": logs["l1_known"]}
        if sdf_term is not None:
            term = sdf_term(pred, mask, indices, step)
            loss = loss + train.sdf_weight * term
            logs["l1_sdf"] = term.detach().item()
        return loss, logs

    loop = LoopConfig.from_settings(train)
    log = LossLog(run.path / "log.csv", resume_step=start) if dist.is_main else None
    save = lambda step, finished: run.save(model, optimizer, step, finished)  # noqa: E731
    return run_loop(
        model, optimizer, loop, batches, loss_fn, save, log, dist, start, desc="train slt", progress=progress,
        on_log=on_log,
    )


class DecodedSDFTerm:
    """The decoded-SDF term of a token trainer (module docstring): ``term(pred, mask, indices, step)`` decodes up to
    ``sdf_tiles`` masked surface tiles per example of the predicted tokens pred [b, T, D] with the frozen P-VAE and
    scores them against the shapes' cached ground-truth tiles (:func:`~poclab.models.surface_loss.decoded_sdf_loss`).
    ``mask`` [b, T] is on the CPU; ``indices`` are the batch's rows of the cache."""

    def __init__(self, decoder: torch.nn.Module, truth_tiles: np.ndarray, train: TokenTrainSettings,
                 dist: Distributed) -> None:
        self.decoder, self.truth_tiles, self.train, self.dist = decoder, truth_tiles, train, dist

    @classmethod
    def setup(cls, train: TokenTrainSettings, model_config: ModelConfig, train_records: Sequence,
              vae_checkpoint: str | os.PathLike, cache: Path, fingerprint: str, dist: Distributed,
              progress: bool) -> "DecodedSDFTerm | None":
        """The term of a run, or None when ``train.sdf_weight`` is 0; rank 0 caches the ground-truth tiles."""
        if train.sdf_weight == 0:
            return None

        def truth(show_progress: bool) -> np.ndarray:  # memory-mapped
            return build_truth_tile_cache(train_records, model_config.tile_size, model_config.resolution, cache,
                                          show_progress, fingerprint)

        tiles = truth(progress) if dist.is_main else None  # rank 0 builds the cache; the others open it after
        dist.barrier()
        decoder = load_frozen_pvae(vae_checkpoint, model_config).to(dist.device).eval()
        return cls(decoder, tiles if tiles is not None else truth(False), train, dist)

    def __call__(self, pred: torch.Tensor, mask: torch.Tensor, indices: np.ndarray, step: int) -> torch.Tensor:
        truth = read_rows(self.truth_tiles, indices)  # [b, T, p, p, p], read from the cache file
        has_surface = torch.from_numpy(np.stack([surface_tiles(shape) for shape in truth]))  # [b, T]
        # its own stream, so that the masks (and so runs without this term) stay what they were
        rng = np.random.default_rng([step_seed(self.train.seed, step, self.dist.rank), 1])
        picks = pick_surface_tiles(mask, has_surface, self.train.sdf_tiles, rng).to(self.dist.device)
        return decoded_sdf_loss(self.decoder, pred, torch.from_numpy(truth).to(self.dist.device), picks,
                                self.train.sdf_inside_weight)


def batch_rows(cache: np.ndarray, indices: np.ndarray) -> torch.Tensor:
    """The rows ``indices`` of a (memory-mapped) cache array as a tensor of their own: only those rows are read,
    into this process's memory (:func:`~poclab.train.latent_cache.read_rows`)."""
    return torch.from_numpy(read_rows(cache, indices))


def check_run(
    model_config: ModelConfig,
    vae_checkpoint: str | os.PathLike,
    run_dir: str | os.PathLike,
    train: SLTTrainConfig = SLTTrainConfig(),
    resume: bool = False,
) -> None:
    """The checks :func:`train_slt` makes of ``run_dir`` (a run to resume or none, the same preset, settings, P-VAE
    and ``init``) and of ``init``, without the data set: call it before loading one, which can take far longer than
    the mistake takes to fix.

    Raises:
        CheckpointError: as :class:`~poclab.train.run_dir.RunDir` (the training shapes are compared later), or
            an ``init`` that is no SLT of this preset's architecture (:func:`initial_slt`).
    """
    train = _resolved(train, model_config)
    inputs = _inputs(vae_checkpoint, train)
    if train.init is not None:
        with torch.random.fork_rng():  # building the model draws weights; the run's own draws stay as they were
            initial_slt(train.init, model_config, grow=False)
        inputs["init_sha256"] = file_sha256(train.init)
    RunDir(run_dir, "slt", model_config, asdict(train), resume, extra=inputs, create=False,
           defaults=asdict(_resolved(SLTTrainConfig(), model_config)))


def _resolved(train: SLTTrainConfig, model_config: ModelConfig) -> SLTTrainConfig:
    """``train`` with the preset's values where it leaves them to the preset, and the refinement of SLT-AD."""
    train = with_preset_defaults(train, PRESET_DEFAULTS, model_config.name)
    return replace(train, refine=(train.refine or RefineSettings()) if train.targets == "refined" else None)


def _inputs(vae_checkpoint: str | os.PathLike, train: SLTTrainConfig) -> dict:
    """What the run learns from besides its shapes and ``init`` (see ``IDENTITY_KEYS``): the P-VAE and the targets."""
    return {"pvae_sha256": file_sha256(vae_checkpoint) if Path(vae_checkpoint).is_file() else None,
            "targets": train.targets}
