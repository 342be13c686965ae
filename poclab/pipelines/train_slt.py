"""Training the SDF-Latent-Transformer on cached P-VAE means of complete shapes (SPEC sections 6 and 7).

Every example is one shape's T tokens with a mask drawn by :func:`~poclab.models.masks.sample_training_mask`
(Random / Octant / Half / Slice, seeded by step, rank and position in the batch); the target is the same tokens, and
the loss is :func:`~poclab.models.slt.slt_loss` (masked and known tokens weighted M/N and (N-M)/N). AdamW with the
preset's betas and weight decay, cosine schedule with warm-up. The P-VAE is frozen and never run during training:
its means come from :mod:`poclab.pipelines.latent_cache`.

With ``targets="refined"`` the run trains **SLT-AD** (paper appendix C.1): the inputs stay the encoder means of the
given tiles (what the SLT sees of a partial shape at completion time), but the targets of every tile, given or not,
are the AutoDecoder-refined codes of the complete shape (:mod:`poclab.pipelines.refine`), cached beside the means.

With ``sdf_weight`` > 0 the loss gains a term that is not the paper's: for up to ``sdf_tiles`` masked tiles per
shape that hold ground-truth surface, the predicted tokens are decoded by the frozen P-VAE and compared with the
shape's SDF (:mod:`poclab.models.surface_loss`; logged as ``l1_sdf``). The latent L1 leaves thin walls out (it
predicts a compromise that decodes to no surface); this term charges every voxel that should be inside and is not.
Its ground-truth tiles are cached once beside the latents (:mod:`poclab.pipelines.truth_tile_cache`).

An SLT whose config has ``retrieval_hint`` (also not the paper's) gets with every example the tokens of the other
training shape nearest at its given tiles (:class:`~poclab.pipelines.retrieval_hint.TrainingHints`, leave-one-out),
none for a ``hint_drop`` share of the examples. With ``hint_only`` only the hint's maps learn: every other weight
stays the ``init`` SLT's, so that without a hint the result completes exactly as that SLT does (one file is then
both the plain SLT and the hinted one).

The run directory has ``checkpoint.pt``, ``log.csv`` (step, lr, loss, l1_masked, l1_known) and, when done,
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
from poclab.models.slt import SLT, grow_depth, slt_loss
from poclab.models.surface_loss import decoded_sdf_loss, pick_surface_tiles
from poclab.pipelines.cache_keys import dataset_fingerprint
from poclab.pipelines.engine import Distributed, LoopConfig, LoopResult, LossLog, run_loop, step_batches, step_seed
from poclab.pipelines.latent_cache import build_latent_cache, load_frozen_pvae
from poclab.pipelines.refine import RefineSettings
from poclab.pipelines.retrieval_hint import TrainingHints
from poclab.pipelines.truth_tile_cache import build_truth_tile_cache
from poclab.pipelines.run_dir import NO_TRAINING_SHAPES, RunDir, portable_settings


@dataclass(frozen=True)
class SLTTrainConfig:
    """Settings of an SLT run; ``None`` takes the preset's ``slt`` value (steps, batch_size, lr, warmup_steps).

    ``targets`` is ``"means"`` (the SLT) or ``"refined"`` (SLT-AD, refined with ``refine``, default
    :class:`RefineSettings`). ``init`` starts the weights from another SLT checkpoint of the same preset instead of
    from ``seed`` (fine-tuning, e.g. on a larger data set); the optimizer and the schedule start afresh. An ``init``
    with fewer layers than the preset, otherwise the same, is grown to the preset's depth by
    :func:`~poclab.models.slt.grow_depth` (its new layers start as the identity). The new checkpoint's ``extra``
    carries the stages it grew from in ``lineage`` (:func:`training_lineage`).
    """

    steps: int | None = None
    batch: int | None = None
    lr: float | None = None
    warmup: int | None = None
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    max_minutes: float | None = None
    stop_at: int | None = None
    targets: str = "means"
    refine: RefineSettings | None = None
    init: str | None = None
    sdf_weight: float = 0.0
    sdf_inside_weight: float = 2.0
    sdf_tiles: int = 4
    hint_drop: float = 0.25
    hint_only: bool = False
    # With sdf_weight > 0: the frozen P-VAE that decodes the SDF term's tiles in the channels-last layout
    # (PVAE.for_inference): its decode and backward about 1.8x faster on a CPU, the same to float32 rounding.
    channels_last: bool = False

    def __post_init__(self) -> None:
        if self.targets not in TARGETS:
            raise ConfigError(f"unknown SLT targets {self.targets!r}; choose one of {', '.join(TARGETS)}")
        if not (self.sdf_weight >= 0 and self.sdf_inside_weight >= 0):
            raise ConfigError("the SDF loss weights (--sdf-loss-weight, --sdf-inside-weight) must be >= 0, got "
                              f"sdf_weight={self.sdf_weight}, sdf_inside_weight={self.sdf_inside_weight}")
        if self.channels_last and self.sdf_weight == 0:
            raise ConfigError("channels_last (--channels-last) lays out the P-VAE of the decoded-SDF loss; "
                              "give sdf_weight (--sdf-loss-weight) too")
        if not 0 <= self.hint_drop <= 1:
            raise ConfigError(f"hint_drop (--hint-drop) must lie in [0, 1], got {self.hint_drop}")
        if self.hint_only and self.init is None:
            raise ConfigError("hint_only (--hint-only) trains the hint's maps of an --init SLT; give --init")
        if self.sdf_tiles <= 0:
            raise ConfigError(f"sdf_tiles (--sdf-tiles) must be positive, got {self.sdf_tiles}")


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
    # a plain SLT may start an SLT with the hint input, whose zero-initialised maps keep the plain one's function
    adds_hint = ours.get("retrieval_hint", False) and not theirs.get("retrieval_hint", False)
    if adds_hint:
        del ours["retrieval_hint"]
    shallower = theirs["layers"] < ours["layers"] and {**theirs, "layers": ours["layers"]} == ours
    if theirs != ours and not shallower:
        diff = ", ".join(f"{k} {theirs.get(k, False)} (preset: {ours.get(k, False)})" for k in {**theirs, **ours}
                         if theirs.get(k, False) != ours.get(k, False))
        fix = ("; add --retrieval-hint to go on training it with its hint input"
               if theirs.get("retrieval_hint", False) and not ours.get("retrieval_hint", False) else "")
        raise CheckpointError(f"{path} is an SLT of another architecture than preset {model_config.name!r}'s "
                              f"({diff}); --init needs one of the same architecture, or one with fewer layers{fix}")
    model = start_from.model
    if shallower and grow:
        model = grow_depth(model, slt_config.layers)  # same function, more layers to learn with
    if adds_hint and grow:
        with_hint = SLT(replace(model.config, retrieval_hint=True))
        missing, unexpected = with_hint.load_state_dict(model.state_dict(), strict=False)
        assert not unexpected and all(k.startswith("hint.") for k in missing), (missing, unexpected)
        model = with_hint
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
    if slt_config.retrieval_hint and len(train_records) < 2:  # leave-one-out needs another shape to retrieve
        raise DatasetError(f"retrieval hints need at least 2 training shapes (one retrieves another), got "
                           f"{len(train_records)}; add shapes, or drop retrieval_hint (--retrieval-hint)")
    if train.hint_only and not slt_config.retrieval_hint:
        raise ConfigError("hint_only (--hint-only) trains the retrieval hint's maps; the SLT needs retrieval_hint "
                          "(--retrieval-hint)")
    train = _resolved(train, model_config)
    dist = Distributed.from_env()
    settings = _recorded_settings(train, slt_config.retrieval_hint)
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
    run = RunDir(run_dir, "slt", model_config, settings, resume, extra=extra)
    cache = Path(cache_dir) if cache_dir is not None else run.path / "cache"

    def cached(refine: RefineSettings | None, show_progress: bool) -> np.ndarray:
        return build_latent_cache(train_records, vae_checkpoint, model_config, cache, show_progress, refine,
                                  fingerprint)

    def truth(show_progress: bool) -> np.ndarray | None:  # the SDF term's ground-truth tiles, memory-mapped
        if train.sdf_weight == 0:
            return None
        return build_truth_tile_cache(train_records, model_config.tile_size, model_config.resolution, cache,
                                      show_progress, fingerprint)

    if dist.is_main:
        cached(None, progress)
        if train.refine is not None:
            cached(train.refine, progress)
        truth(progress)
    dist.barrier()
    truth_tiles = truth(False)
    latents = torch.from_numpy(cached(None, False))
    targets = latents if train.refine is None else torch.from_numpy(cached(train.refine, False))

    torch.manual_seed(train.seed)  # the initial weights
    model = SLT(slt_config)
    if train.init is not None:
        model.load_state_dict(initial_slt(train.init, model_config).state_dict())
    model = model.to(dist.device)
    if train.hint_only:  # the rest is frozen: no gradient, no weight decay, not in the optimizer
        for name, parameter in model.named_parameters():
            parameter.requires_grad_(name.startswith("hint."))
    optimizer = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad], lr=train.lr, betas=slt_config.betas,
        weight_decay=slt_config.weight_decay,
    )
    start = run.restore(model, optimizer)
    batches = step_batches(len(latents), train.batch, train.seed, start, dist)

    hints = TrainingHints(latents, train.hint_drop) if slt_config.retrieval_hint else None

    decoder = None
    if train.sdf_weight > 0:
        decoder = load_frozen_pvae(vae_checkpoint, model_config).to(dist.device)
        decoder = decoder.for_inference() if train.channels_last else decoder.eval()

    def loss_fn(module: torch.nn.Module, step: int, indices: np.ndarray):
        rows = torch.from_numpy(indices)
        tokens = latents[rows].to(dist.device)  # [b, T, D]
        mask = training_masks(
            len(indices), model_config.tiles_per_axis, slt_config.random_mask_ratio, train.seed, step, dist.rank
        )  # [b, T]; kept on the CPU for the picks below
        on_device = mask.to(dist.device)
        hint = None
        if hints is not None:  # its own stream too; drawn before the SDF term's picks
            hint = hints.hints(rows, mask, np.random.default_rng([step_seed(train.seed, step, dist.rank), 2]))
            hint = hint.to(dist.device)  # [b, T, D]
        pred = module(tokens, on_device, hint)  # [b, T, D]
        loss, logs = slt_loss(pred, targets[rows].to(dist.device), on_device)
        logs = {"l1_masked": logs["l1_masked"], "l1_known": logs["l1_known"]}
        if decoder is not None:
            truth = np.asarray(truth_tiles[indices])  # [b, T, p, p, p], read from the memory map
            has_surface = torch.from_numpy(np.stack([surface_tiles(shape) for shape in truth]))  # [b, T]
            # its own stream, so that the masks (and so runs without this term) stay what they were
            rng = np.random.default_rng([step_seed(train.seed, step, dist.rank), 1])
            picks = pick_surface_tiles(mask, has_surface, train.sdf_tiles, rng).to(dist.device)
            sdf_term = decoded_sdf_loss(decoder, pred, torch.from_numpy(truth).to(dist.device), picks,
                                        train.sdf_inside_weight)
            loss = loss + train.sdf_weight * sdf_term
            logs["l1_sdf"] = sdf_term.detach().item()
        return loss, logs

    loop = LoopConfig.from_settings(train)
    log = LossLog(run.path / "log.csv", resume_step=start) if dist.is_main else None
    save = lambda step, finished: run.save(model, optimizer, step, finished)  # noqa: E731
    return run_loop(
        model, optimizer, loop, batches, loss_fn, save, log, dist, start, desc="train slt", progress=progress,
        on_log=on_log,
    )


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
        CheckpointError: as :class:`~poclab.pipelines.run_dir.RunDir` (the training shapes are compared later), or
            an ``init`` that is no SLT of this preset's architecture (:func:`initial_slt`).
    """
    train = _resolved(train, model_config)
    inputs = _inputs(vae_checkpoint, train)
    if train.init is not None:
        with torch.random.fork_rng():  # building the model draws weights; the run's own draws stay as they were
            initial_slt(train.init, model_config, grow=False)
        inputs["init_sha256"] = file_sha256(train.init)
    settings = _recorded_settings(train, model_config.slt.retrieval_hint)
    RunDir(run_dir, "slt", model_config, settings, resume, extra=inputs, create=False)


def _resolved(train: SLTTrainConfig, model_config: ModelConfig) -> SLTTrainConfig:
    """``train`` with the preset's values where it leaves them to the preset, and the refinement of SLT-AD."""
    slt_config = model_config.slt
    return replace(
        train,
        steps=train.steps or slt_config.steps,
        batch=train.batch or slt_config.batch_size,
        lr=slt_config.lr if train.lr is None else train.lr,
        warmup=slt_config.warmup_steps if train.warmup is None else train.warmup,
        refine=(train.refine or RefineSettings()) if train.targets == "refined" else None,
    )


def _recorded_settings(train: SLTTrainConfig, hint: bool) -> dict:
    """The settings a run's checkpoint records (and a resume compares) for the resolved ``train`` of an SLT with
    (``hint``) or without the retrieval hint input."""
    settings = asdict(train)
    if train.targets == "means":
        # runs of the plain SLT record exactly the settings they did before SLT-AD existed, so they still resume
        del settings["targets"], settings["refine"]
    if train.init is None:
        del settings["init"]  # likewise for runs that start from random weights
    if train.sdf_weight == 0:
        for key in ("sdf_weight", "sdf_inside_weight", "sdf_tiles"):
            del settings[key]  # likewise for runs with the paper's loss alone
    if not hint:
        del settings["hint_drop"]  # likewise for SLTs without the hint input
    if not train.hint_only:
        del settings["hint_only"]  # likewise for runs that train every weight
    if not train.channels_last:
        del settings["channels_last"]  # likewise for runs in the default layout
    return settings


def _inputs(vae_checkpoint: str | os.PathLike, train: SLTTrainConfig) -> dict:
    """What the run learns from besides its shapes and ``init`` (see ``IDENTITY_KEYS``): the P-VAE and the targets."""
    return {"pvae_sha256": file_sha256(vae_checkpoint) if Path(vae_checkpoint).is_file() else None,
            "targets": train.targets}
