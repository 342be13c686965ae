"""Shape completion with a trained P-VAE and SDF-Latent-Transformer (paper section 3.2, Figure 1).

The paper's path, for one shape given as an N^3 SDF grid (cube units, negative inside; ``docs/conventions.md``),
is :meth:`Completer.complete_grid`:

1. cut the grid into T^3 tiles of p^3 samples and encode the *given* tiles with the P-VAE (posterior means of the
   tiles divided by their side 2p/N); the unknown tiles are never encoded, the SLT puts its mask token there;
2. one SLT forward pass predicts all T^3 tokens;
3. the P-VAE decoder turns the predicted tokens of the unknown tiles back into tiles, multiplied back to cube units,
   and the tiles are put together into the completed grid.

:meth:`Completer.complete` wraps it: it checks the input, adds notes, runs marching cubes and times each stage.
Optional steps are choices made when the completer is built, not branches of that path: the engine of the SLT's
forward pass (``runtime``), and what the completion keeps of the given tiles (``keep_given``; the paper only says
that the SLT "predicts proper latent codes for all masked tokens"):

- ``"sdf"`` (default): the given tiles keep the input's own SDF values; only the unknown tiles are decoded, so a
  completion differs from the "input only" baseline in the unknown region alone;
- ``"latents"``: the given tiles keep their encoder means instead of the SLT's outputs, and every tile is decoded
  (the given region then carries the P-VAE's reconstruction error);
- ``"predicted"``: the SLT's outputs are decoded for every tile, given ones included.

Masks follow the MAE convention: ``mask[t] = True`` means tile t is unknown. Known-empty tiles count as given
(paper section 3.2, :mod:`poclab.models.masks`): every given tile is encoded, whether or not it holds surface,
because an empty tile still carries the distances to the surface around it. A mask with no given tile is
unconditional generation: it still completes, and the result says so in its ``warnings``; so does a mask whose
given tiles hold no part of the shape (the SLT then knows only where the shape is not).

Everything runs in eval mode under ``torch.no_grad``, so the same input gives the same output, bit for bit.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import trimesh

from poclab.errors import CheckpointError, ConfigError, MaskError
from poclab.geometry.tile_sampling import denormalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles, replace_tiles
from poclab.models.checkpoint import Checkpoint, default_checkpoint, file_sha256, load_checkpoint
from poclab.models.config import ModelConfig
from poclab.models.grid_codes import decode_grid, encode_grid
from poclab.models.masks import task_mask
from poclab.models.pvae import PVAE
from poclab.models.slt import SLT
from poclab.complete.onnx_runtime import RUNTIMES, OnnxSLT
from poclab.complete.shape_input import check_grid, surface_mesh

UNCONDITIONAL_WARNING = "no tile is given: this is unconditional generation, not completion"
NOTHING_GIVEN_WARNING = ("the given tiles hold no part of the shape (every given sample is outside): the completion "
                         "is a guess, close to unconditional generation")
KEEP_GIVEN = ("sdf", "latents", "predicted")  # what a completion keeps of the given tiles (module docstring)


@dataclass(frozen=True)
class CompletionResult:
    """One completed shape.

    Attributes:
        sdf: (N, N, N) float32 completed SDF in cube units (the unknown tiles decoded from the SLT's tokens, the
            given ones as the completer's ``keep_given`` says).
        mesh: marching cubes of ``sdf`` in cube coordinates (empty when the completion has no zero crossing).
        mask: (T^3,) bool, True = unknown: the mask the SLT saw.
        given: indices of the given tiles (``~mask``), in token order.
        timings: milliseconds per stage: ``encode``, ``slt``, ``decode``, ``marching_cubes``, ``total``.
        warnings: human-readable notes (unconditional generation, empty surface).
    """

    sdf: np.ndarray
    mesh: trimesh.Trimesh
    mask: np.ndarray
    given: tuple[int, ...]
    timings: dict[str, float]
    warnings: tuple[str, ...] = field(default_factory=tuple)


class Completer:
    """A loaded P-VAE and SLT of one :class:`ModelConfig`, ready to complete N^3 grids.

    Args:
        pvae: the P-VAE of ``config.vae``; put in eval mode with channels-last weights, in place
            (:meth:`~poclab.models.pvae.PVAE.for_inference`).
        slt: the SLT of ``config.slt``.
        config: the shared model configuration (resolution N, tile size p, token size, the SLT's settings).
        pvae_path: the P-VAE's checkpoint file, which names caches of its latents (None for unsaved models).
        keep_given: what the completion keeps of the given tiles, one of :data:`KEEP_GIVEN`.
        runtime: the engine of the SLT's forward pass, one of :data:`RUNTIMES`: ``"torch"`` (default),
            ``"onnx"`` (ONNX Runtime, :mod:`poclab.complete.onnx_runtime`: the same outputs to float32 rounding,
            faster for one shape on a CPU) or ``"onnx-int8"`` (its weight products in 8-bit integers: faster
            again, outputs close to but not the same as float32's); both need the ``onnx`` extra. The P-VAE runs in
            torch either way.
    """

    def __init__(
        self,
        pvae: PVAE,
        slt: SLT,
        config: ModelConfig,
        pvae_path: Path | None = None,
        keep_given: str = "sdf",
        runtime: str = "torch",
    ) -> None:
        if keep_given not in KEEP_GIVEN:
            raise MaskError(f"unknown keep_given {keep_given!r}; choose one of {', '.join(KEEP_GIVEN)}")
        if runtime not in RUNTIMES:
            raise ConfigError(f"unknown runtime {runtime!r}; choose one of {', '.join(RUNTIMES)}")
        self.pvae = pvae.for_inference()  # eval mode, channels-last weights (faster 3D convolutions)
        self.slt = slt.eval()
        self.config = config
        self.pvae_path = pvae_path
        self.keep_given = keep_given
        self.runtime = runtime
        # (tokens [B, T, D], mask [B, T]) -> tokens [B, T, D], on the chosen engine
        self.slt_forward = self.slt if runtime == "torch" else OnnxSLT(self.slt, int8=runtime == "onnx-int8")

    @classmethod
    def from_checkpoints(
        cls,
        pvae_path: str | Path | None = None,
        slt_path: str | Path | None = None,
        preset: str | None = None,
        keep_given: str = "sdf",
        runtime: str = "torch",
    ) -> "Completer":
        """Load both models (the shipped tiny weights when a path is None); ``keep_given``, ``runtime`` as in the
        constructor.

        Raises:
            CheckpointError: a file is missing, truncated or foreign, is of another preset than ``preset``, or the
                SLT was trained on the latents of another P-VAE (preset, resolution, architecture or, when the SLT
                checkpoint records it, the P-VAE file's SHA-256).
        """
        # None means "the shipped file"; anything else is a path (an empty string is no path, not the default)
        pvae_path, slt_path = (checkpoint_path(p, kind) for p, kind in ((pvae_path, "pvae"), (slt_path, "slt")))
        pvae_ckpt = load_checkpoint(pvae_path, "pvae", expect_preset=preset)
        slt_ckpt = load_slt_over(pvae_ckpt.config, pvae_path, slt_path)
        # the grid and the P-VAE from the P-VAE's checkpoint, the transformer's settings from the SLT's own
        config = replace(pvae_ckpt.config, slt=slt_ckpt.config.slt)
        return cls(pvae_ckpt.model, slt_ckpt.model, config, pvae_path, keep_given, runtime)

    def with_runtime(self, runtime: str) -> "Completer":
        """The same models and settings with the SLT's forward pass on ``runtime`` (one of :data:`RUNTIMES`)."""
        return Completer(self.pvae, self.slt, self.config, self.pvae_path, self.keep_given, runtime)

    @property
    def tiles_per_axis(self) -> int:
        return self.config.tiles_per_axis

    def encode_grid(self, sdf: np.ndarray, which: np.ndarray | None = None) -> torch.Tensor:
        """(N, N, N) SDF in cube units -> tokens [T^3, D] float32 (P-VAE posterior means).

        ``which`` (T^3,) bool selects the tiles to encode; the others are left as zero tokens (they are unknown and
        the SLT replaces them by its mask token). All tiles are encoded when it is None.
        """
        which = None if which is None else self.check_mask(which)  # the same shapes a mask may take
        return encode_grid(self.pvae, check_grid(sdf, self.config.resolution), self.config.resolution, which)

    def decode_tokens(self, tokens: torch.Tensor) -> np.ndarray:
        """Tokens [T^3, D] -> the (N, N, N) float32 SDF grid in cube units."""
        return decode_grid(self.pvae, tokens, self.config.resolution)

    @torch.no_grad()
    def predict_tokens(self, tokens: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
        """One SLT forward pass: tokens [T^3, D] and mask (T^3,) bool (True = unknown) -> tokens [T^3, D]."""
        mask_t = torch.from_numpy(np.asarray(mask, bool))[None]  # [1, T^3]
        return self.slt_forward(tokens[None], mask_t)[0]

    def complete(self, sdf: np.ndarray, mask: np.ndarray) -> CompletionResult:
        """Complete ``sdf`` from its given tiles: :meth:`complete_grid`, then marching cubes.

        Args:
            sdf: (N, N, N) SDF in cube units; only the tiles with ``mask == False`` are read.
            mask: (T^3,) bool in token order, True = unknown (or (T, T, T), indexed [i, j, k]).

        Raises:
            ResolutionError: the grid is not N^3 for this model's N.
            MaskError: the mask has the wrong size.
        """
        start = time.perf_counter()
        sdf = check_grid(sdf, self.config.resolution)
        mask = self.check_mask(mask)
        notes = self.input_notes(sdf, mask)
        timings: dict[str, float] = {}
        completed = self.complete_grid(sdf, mask, timings)
        t0 = time.perf_counter()
        mesh = surface_mesh(completed)
        timings["marching_cubes"] = _ms(time.perf_counter() - t0)
        if len(mesh.faces) == 0:
            notes.append("the completed SDF has no zero crossing: the mesh is empty")
        timings["total"] = _ms(time.perf_counter() - start)
        given = tuple(int(i) for i in np.flatnonzero(~mask))
        return CompletionResult(completed, mesh, mask, given, timings, tuple(notes))

    def complete_grid(
        self,
        sdf: np.ndarray,
        mask: np.ndarray,
        timings: dict[str, float] | None = None,
        keep_given: str | None = None,
    ) -> np.ndarray:
        """Encode the given tiles, one SLT pass, decode the unknown tiles: the (N, N, N) grid in cube units.

        For a checked grid and a flat (T^3,) bool mask. ``keep_given`` overrides the completer's (a refinement pass
        with nothing masked needs ``"predicted"``, or it would return its input). Adds the milliseconds of each
        stage to ``timings["encode" | "slt" | "decode"]`` when given (summed, so chained passes accumulate).
        """
        keep = self.keep_given if keep_given is None else keep_given
        with _timed(timings, "encode"):
            tokens = self.encode_grid(sdf, which=~mask)  # [T^3, D], zeros at the unknown tiles
        with _timed(timings, "slt"):
            predicted = self.predict_tokens(tokens, mask)  # [T^3, D]
        with _timed(timings, "decode"):
            grid = self.decode_keeping_given(predicted, sdf, mask, keep, given_tokens=tokens)  # [N, N, N]
        check_model_output(grid, self.pvae_path)
        return grid

    def input_notes(self, sdf: np.ndarray, mask: np.ndarray) -> list[str]:
        """Warnings about what the given tiles say: nothing at all, or nothing of the shape."""
        if not (~mask).any():
            return [UNCONDITIONAL_WARNING]
        given_min = grid_to_tiles(sdf, self.config.tile_size)[~mask].min()  # any given sample inside?
        return [NOTHING_GIVEN_WARNING] if given_min > 0 else []

    def decode_keeping_given(
        self,
        tokens: torch.Tensor,
        sdf: np.ndarray,
        mask: np.ndarray,
        keep_given: str | None = None,
        given_tokens: torch.Tensor | None = None,
    ) -> np.ndarray:
        """Tokens [T^3, D] -> the (N, N, N) float32 grid, the given tiles (``mask`` False) kept as ``keep_given``
        (default: the completer's) says.

        With ``"sdf"`` only the unknown tiles are decoded (half the decoder's work on the Half task) and the given
        ones are ``sdf``'s; with ``"latents"`` the given tiles decode ``given_tokens`` [T^3, D] (their encoder
        means; default: ``tokens`` as they are); with ``"predicted"`` every token of ``tokens`` is decoded.
        """
        keep = self.keep_given if keep_given is None else keep_given
        if keep == "latents" and given_tokens is not None:
            given = torch.from_numpy(~np.asarray(mask, bool))
            tokens = tokens.clone()
            tokens[given] = given_tokens[given]
        if keep != "sdf":
            return self.decode_tokens(tokens)
        if not mask.any():
            return np.asarray(sdf, dtype=np.float32).copy()
        unknown = tokens[torch.from_numpy(mask)]
        return self.paste_unknown(self.pvae.decode_tokens(unknown).numpy(), sdf, mask)

    def paste_unknown(self, decoded: np.ndarray, sdf: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``sdf`` with its unknown tiles (``mask`` True) replaced by ``decoded`` [M, p, p, p], tile-normalized."""
        return replace_tiles(sdf, mask, denormalize_grid_tiles(decoded, self.config.resolution), self.config.tile_size)

    @classmethod
    def random(cls, preset: str = "tiny", seed: int = 0) -> "Completer":
        """A completer of ``preset`` with randomly initialized weights (seeded): for timing and plumbing only."""
        config = ModelConfig.preset(preset)
        torch.manual_seed(seed)
        return cls(PVAE(config.vae), SLT(config.slt), config)

    def complete_task(self, sdf: np.ndarray, task: str, seed: int = 0) -> CompletionResult:
        """Complete ``sdf`` for an evaluation task (``half``, ``oct``, ``r25``, ``r50``, ``r75``; seeded)."""
        return self.complete(sdf, task_mask(task, self.tiles_per_axis, seed))

    def reconstruct(self, sdf: np.ndarray) -> np.ndarray:
        """P-VAE encode-decode of every tile (no SLT): the (N, N, N) reconstruction of ``sdf``."""
        return self.decode_tokens(self.encode_grid(sdf))

    def check_mask(self, mask: np.ndarray) -> np.ndarray:
        """``mask`` as a flat (T^3,) bool array: (T^3,) or (T, T, T) [i, j, k], bool or 0/1 integers; else
        MaskError."""
        mask = np.asarray(mask)
        t, n = self.tiles_per_axis, self.config.n_tokens
        shaped = mask.shape in ((n,), (t, t, t))
        binary = mask.dtype == bool or (mask.dtype.kind in "ui" and np.isin(mask, (0, 1)).all())
        if not (shaped and binary):
            raise MaskError(
                f"a tile mask for this model needs {n} boolean entries, shaped ({n},) or ({t}, {t}, {t}) "
                f"({t}^3 tiles, True = unknown), got shape {mask.shape} of {mask.dtype}"
                + ("" if binary or not shaped else " with values other than 0 and 1" if mask.dtype.kind in "ui"
                   else "; pass a bool or 0/1 integer array (True or 1 = unknown)")
            )
        return mask.reshape(-1).astype(bool)


def load_slt_over(pvae_config: ModelConfig, pvae_path: Path, slt_path: Path, kind: str = "slt") -> Checkpoint:
    """The SLT checkpoint (or with ``kind="sampler"`` the flow sampler's) at ``slt_path``, checked to read the tokens of the P-VAE of ``pvae_config`` saved at
    ``pvae_path``: the same preset, resolution and P-VAE architecture, and, when the SLT records it, the P-VAE
    file's SHA-256.

    Raises:
        CheckpointError: the file is missing, truncated or foreign, or was trained on another P-VAE's latents.
    """
    slt_ckpt = load_checkpoint(slt_path, kind, expect_preset=pvae_config.name,
                               expect_resolution=pvae_config.resolution)
    name = "SLT" if kind == "slt" else kind
    if slt_ckpt.config.vae != pvae_config.vae:
        raise CheckpointError(
            f"the {name} {slt_ckpt.path} was trained on latents of another P-VAE configuration than "
            f"{pvae_path}; pass the P-VAE checkpoint it was trained with"
        )
    recorded = slt_ckpt.extra.get("pvae_sha256")
    if recorded is not None and recorded != file_sha256(pvae_path):
        raise CheckpointError(
            f"the {name} {slt_ckpt.path} was trained on latents of another P-VAE file than {pvae_path}; "
            "pass the P-VAE checkpoint it was trained with (--vae)"
        )
    return slt_ckpt


def checkpoint_path(path, kind: str, shipped: Path | None = None) -> Path:
    """``path`` as a Path; for None, ``shipped`` or else the shipped checkpoint of ``kind``; CheckpointError for
    what is no path."""
    if path is None:
        return shipped if shipped is not None else default_checkpoint(kind)
    if not isinstance(path, (str, os.PathLike)) or str(path) == "":
        raise CheckpointError(f"the {kind} checkpoint must be a file path (str or os.PathLike), got {path!r}; "
                              "pass None for the shipped one")
    return Path(path)


def check_model_output(grid: np.ndarray, pvae_path: Path | None) -> None:
    """Raise CheckpointError when a decoded grid holds NaN or infinite values: the input was checked to be finite,
    so the weights are at fault (a damaged file, or a training run that diverged), not the user's shape."""
    if not np.isfinite(grid).all():
        named = f" (P-VAE {pvae_path})" if pvae_path is not None else ""
        raise CheckpointError(f"the models produced NaN or infinite values{named}: a checkpoint is damaged or its "
                              "training diverged; use other weights (--vae, --checkpoint) or retrain")


def _ms(seconds: float) -> float:
    return round(1000.0 * seconds, 3)


@contextmanager
def _timed(timings: dict[str, float] | None, key: str):
    """Add the milliseconds the block takes to ``timings[key]`` (nothing when ``timings`` is None)."""
    start = time.perf_counter()
    yield
    if timings is not None:
        timings[key] = round(timings.get(key, 0.0) + _ms(time.perf_counter() - start), 3)

