"""Surface rescue: commit a completed tile that decodes to nothing to the nearest training tile with surface.

Why. The SLT regresses the latents of the unknown tiles (paper section 3.2), one answer per tile. Where the given tiles
make a part certain but not its place (the top of a table seen from a lower octant: there is a top, but at which
height?), the regression lands between the latents of the possibilities, and the P-VAE decodes such an in-between
latent to an SDF that stays just above zero: the tile comes out empty, and the part is missing from the mesh.
Such missing parts set the largest Chamfer distances of a task like Oct, and a few of them are enough for retrieval,
which pastes in one whole training shape and never leaves a part out, to beat the SLT's mean CD there (the model
card).

What. A bank of *exemplars*: the P-VAE latents of every tile of the training shapes (the latent cache the SLT trained
on), each marked *surface* when its ground-truth tile holds surface (:func:`poclab.models.masks.surface_tiles`) and
*empty* otherwise. For each unknown tile whose decoded SDF has no zero crossing, with ``d_s`` the L2 distance of its
predicted latent to the nearest surface exemplar and ``d_e`` to the nearest empty one: if ``d_s < ratio * d_e``, the
tile's latent becomes that surface exemplar. With ``ratio = 1`` this is a nearest-neighbour vote between the two
kinds of tile; above 1 it leans towards surface, as a missing part costs a Chamfer distance far larger than a
spurious patch next to the shape does. Tiles that decode to a surface are never touched, so the rescue only ever
adds surface where the SLT's own decoding has none.

What it does not do. The surface exemplar nearest to an in-between latent is often a tile with little surface in
it, so a rescued tile often holds a sliver, not the missing part (a table's top comes back as a few inside samples
where the ground truth holds a plate), and a rescued tile may lie where the ground truth is empty. A mean Chamfer
distance still falls a lot, because the ground truth's points on a missing part are far nearer a sliver in its
middle than anything else; F1 and CMP, which count matched surface, barely move. The model card has the figures.

This is a step after the paper's single pass, not part of it, and no core command runs it:
:class:`RescueCompleter` is a :class:`~poclab.complete.completer.Completer` that applies it between the SLT and the
decoder. The default ``ratio``, 1.2, was chosen on validation shapes, never on test shapes (the model card has the
sweep). The search is exact, one matrix product per shape. The exemplars take S * T * D * 4 bytes of memory for S
training shapes.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from poclab.complete.completer import CompletionResult, Completer
from poclab.errors import CheckpointError, ConfigError, DatasetError, ResolutionError
from poclab.geometry.tiles import grid_to_tiles
from poclab.models.masks import surface_tiles
from poclab.train.latent_cache import build_latent_cache

DEFAULT_RATIO = 1.2  # chosen on the validation split, see the model card


@dataclass(frozen=True)
class RescueResult:
    """What the rule did to M predicted latents.

    Attributes:
        latents: [M, D] after the rescue.
        rescued: [M] bool, True where a surface exemplar replaced the latent.
        d_surface, d_empty: [M] the L2 distances the rule compared, to the nearest exemplar with surface and
            without (for plots and diagnosis: :mod:`poclab.experiments.rescue_diagnosis`).
    """

    latents: torch.Tensor
    rescued: torch.Tensor
    d_surface: torch.Tensor
    d_empty: torch.Tensor


class SurfaceRescue:
    """Exemplar latents of training tiles, with and without surface, and the rescue rule (module docstring).

    Args:
        surface: [Ms, D] float32 latents of training tiles that hold surface.
        empty: [Me, D] float32 latents of training tiles that do not.
        ratio: the rule's ``ratio`` (> 0): a tile is rescued when ``d_s < ratio * d_e``.
    """

    def __init__(self, surface: torch.Tensor, empty: torch.Tensor, ratio: float = DEFAULT_RATIO) -> None:
        if not ratio > 0:
            raise ConfigError(f"the rescue ratio must be positive, got {ratio}")
        if surface.ndim != 2 or empty.ndim != 2 or surface.shape[1] != empty.shape[1]:
            raise ResolutionError(
                f"exemplars must be [M, D] with one D, got {tuple(surface.shape)} and {tuple(empty.shape)}"
            )
        if len(surface) == 0 or len(empty) == 0:
            raise DatasetError(
                f"the rescue needs training tiles with and without surface, got {len(surface)} and {len(empty)}; "
                "build it from a training split of whole shapes"
            )
        self.surface = surface.float().contiguous()
        self.empty = empty.float().contiguous()
        self.ratio = float(ratio)
        # |b|^2 of every exemplar, so that a query costs one matrix product (see _nearest)
        self._surface_sq = (self.surface**2).sum(1)
        self._empty_sq = (self.empty**2).sum(1)

    @classmethod
    def from_training_shapes(
        cls, tokens: np.ndarray, sdfs: Iterable[np.ndarray], tile_size: int, ratio: float = DEFAULT_RATIO
    ) -> "SurfaceRescue":
        """Exemplars from the latents ``tokens`` [S, T, D] of S training shapes and their (N, N, N) SDF grids
        (the same shapes in the same order; a tile is a surface exemplar when its ground-truth tile holds surface).
        """
        tokens = np.asarray(tokens, np.float32)
        flags = [surface_tiles(grid_to_tiles(np.asarray(sdf), tile_size)) for sdf in sdfs]  # S x [T]
        if tokens.ndim != 3 or len(flags) != len(tokens) or any(len(f) != tokens.shape[1] for f in flags):
            raise ResolutionError(
                f"latents {tokens.shape} do not match the {len(flags)} grids of {tile_size}^3 tiles they came from"
            )
        surface = torch.from_numpy(np.concatenate(flags)) if flags else torch.zeros(0, dtype=torch.bool)
        latents = torch.from_numpy(tokens.reshape(-1, tokens.shape[-1]))  # [S*T, D]
        return cls(latents[surface], latents[~surface], ratio)

    @classmethod
    def from_latent_cache(
        cls, completer, records: Sequence, cache_dir: str | os.PathLike, ratio: float = DEFAULT_RATIO,
        progress: bool = True, data_fingerprint: str | None = None,
    ) -> "SurfaceRescue":
        """Exemplars from the training shapes ``records`` (a :class:`~poclab.data.dataset.ShapeRecord` sequence)
        and their cached P-VAE latents (:mod:`poclab.train.latent_cache`, the cache the SLT and the retrieval
        baseline use), encoding only what the cache lacks. ``completer`` must be loaded from checkpoints."""
        if completer.pvae_path is None:
            raise CheckpointError("the latent cache is keyed by a P-VAE checkpoint file; load the completer from one")
        tokens = build_latent_cache(records, completer.pvae_path, completer.config, cache_dir, progress=progress,
                                    data_fingerprint=data_fingerprint)
        return cls.from_training_shapes(tokens, (r.sdf for r in records), completer.config.tile_size, ratio)

    def with_ratio(self, ratio: float) -> "SurfaceRescue":
        """The same exemplars under another ``ratio``."""
        return SurfaceRescue(self.surface, self.empty, ratio)

    @torch.no_grad()
    def distances(self, latents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the rule reads: latents [M, D] -> (d_surface [M], nearest_surface [M], d_empty [M]), the L2
        distances to the nearest surface and empty exemplar and the row of ``surface`` that is nearest."""
        latents = latents.float()
        d_surface, nearest_surface = _nearest(latents, self.surface, self._surface_sq)  # [M], [M]
        d_empty, _ = _nearest(latents, self.empty, self._empty_sq)  # [M]
        return d_surface, nearest_surface, d_empty

    @torch.no_grad()
    def rescue(self, latents: torch.Tensor, has_surface: torch.Tensor) -> RescueResult:
        """Apply the rule to predicted ``latents`` [M, D] whose decoded tiles hold surface where ``has_surface``
        [M] bool is True (those are kept as they are)."""
        latents = latents.float()
        d_surface, nearest_surface, d_empty = self.distances(latents)
        rescued = ~has_surface.bool() & (d_surface < self.ratio * d_empty)
        out = latents.clone()
        out[rescued] = self.surface[nearest_surface[rescued]]
        return RescueResult(out, rescued, d_surface, d_empty)

    def rescue_unknown(
        self, tokens: torch.Tensor, mask: np.ndarray, decoded_unknown: np.ndarray
    ) -> tuple[torch.Tensor, np.ndarray]:
        """A completion's tokens [T, D] with the rule applied to its unknown tiles (``mask`` (T,) bool, True =
        unknown), given those tiles decoded, ``decoded_unknown`` [M, p, p, p] (negative inside; the caller decodes
        them, so that it can keep the decode where nothing is rescued): -> (tokens [T, D], rescued (T,) bool)."""
        mask = np.asarray(mask, bool)
        rescued = np.zeros(len(mask), bool)
        if not mask.any():
            return tokens, rescued
        unknown = torch.from_numpy(mask)
        has_surface = torch.from_numpy(surface_tiles(decoded_unknown))
        result = self.rescue(tokens[unknown], has_surface)
        out = tokens.clone()
        out[unknown] = result.latents
        rescued[mask] = result.rescued.numpy()
        return out, rescued


def _nearest(queries: torch.Tensor, bank: torch.Tensor, bank_sq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """L2 distance [M] and index [M] of each query's nearest row of ``bank``: |q|^2 - 2 q.b + |b|^2, minimized."""
    squared = (queries**2).sum(1, keepdim=True) - 2.0 * queries @ bank.T + bank_sq[None]  # [M, B]
    value, index = squared.min(dim=1)
    return value.clamp_min(0.0).sqrt(), index


class RescueCompleter(Completer):
    """A completer whose SLT output goes through ``rescue`` before decoding: the paper's path plus one step.

    :meth:`complete` returns a :class:`RescuedCompletion`, which also names the tiles the rule replaced.
    """

    def __init__(self, completer: Completer, rescue: SurfaceRescue) -> None:
        super().__init__(completer.pvae, completer.slt, completer.config, completer.pvae_path, completer.keep_given,
                         completer.runtime)
        self.rescue = rescue
        self.last_rescued = np.zeros(completer.config.n_tokens, bool)

    @torch.no_grad()
    def predict_tokens(self, tokens: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
        """The SLT's tokens [T^3, D], the unknown ones that decode to no surface rescued (:meth:`SurfaceRescue.
        rescue_unknown`); the rescued tiles are kept in ``last_rescued`` (T^3,) bool."""
        predicted = super().predict_tokens(tokens, mask)  # [T^3, D]
        mask = np.asarray(mask, bool)
        self.last_rescued = np.zeros(len(mask), bool)
        if mask.any():  # the rule reads which unknown tiles decode to no surface
            decoded = self.pvae.decode_tokens(predicted[torch.from_numpy(mask)]).numpy()  # [M, p, p, p]
            predicted, self.last_rescued = self.rescue.rescue_unknown(predicted, mask, decoded)
        return predicted

    def complete(self, sdf: np.ndarray, mask: np.ndarray) -> "RescuedCompletion":
        result = super().complete(sdf, mask)
        rescued = tuple(int(i) for i in np.flatnonzero(self.last_rescued))
        return RescuedCompletion(**{f: getattr(result, f) for f in result.__dataclass_fields__}, rescued=rescued)


@dataclass(frozen=True)
class RescuedCompletion(CompletionResult):
    """A :class:`~poclab.complete.completer.CompletionResult` and ``rescued``: the indices of the unknown tiles the
    surface rescue replaced (token order)."""

    rescued: tuple[int, ...] = ()

