"""Two baselines for the completion table: "input only" and "retrieval".

- **Input only** completes nothing: the given tiles are kept and the unknown region is empty space
  (:func:`poclab.complete.shape_input.partial_sdf`). It tells how much of each metric the input alone earns.
- **Retrieval** pastes in a training shape: among the P-VAE latents of the training shapes, take the shape whose
  latents at the *given* tiles are nearest to the query's (sum of squared L2 distances over the given tokens), copy
  its latents into the unknown tiles, keep the query's own latents at the given tiles, and decode all of them with
  the same P-VAE decoder as the SLT. The given tiles are then kept as the completer keeps them
  (:data:`~poclab.complete.completer.KEEP_GIVEN`: with ``"sdf"`` the input's own values), so retrieval and the SLT
  differ only in what they put into the unknown tiles. Ties go to the first shape in the index; with no given tile every shape ties,
  so the first one is returned (unconditional "generation" by retrieval is just a fixed shape).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from tqdm.auto import tqdm

from poclab.errors import CheckpointError, DatasetError, ResolutionError
from poclab.complete.completer import Completer
from poclab.train.latent_cache import build_latent_cache
from poclab.complete.shape_input import partial_sdf, surface_mesh


@dataclass(frozen=True)
class BaselineResult:
    """A baseline's completion: ``sdf`` (N, N, N) float32 in cube units, its ``mesh``, and for retrieval the id of
    the training shape that was pasted in (None for input only)."""

    sdf: np.ndarray
    mesh: trimesh.Trimesh
    retrieved_id: str | None = None


def input_only(sdf: np.ndarray, mask: np.ndarray, tile_size: int) -> BaselineResult:
    """The given tiles alone, unknown tiles empty: ``mask`` (T^3,) bool, True = unknown."""
    grid = partial_sdf(sdf, mask, tile_size)
    return BaselineResult(grid, surface_mesh(grid))


@dataclass(frozen=True)
class RetrievalIndex:
    """P-VAE latents of the training shapes: ``tokens`` [S, T^3, D] float32 and one ``shape_ids`` entry per shape."""

    tokens: np.ndarray
    shape_ids: tuple[str, ...]

    def __post_init__(self) -> None:
        if self.tokens.ndim != 3 or len(self.tokens) != len(self.shape_ids):
            raise ResolutionError(
                f"a retrieval index needs tokens [S, T, D] and S ids, got {self.tokens.shape} and "
                f"{len(self.shape_ids)} ids"
            )
        if len(self.shape_ids) == 0:
            raise DatasetError("the retrieval index is empty; build it from a split that holds shapes")

    @classmethod
    def from_latent_cache(
        cls, completer: Completer, records: Sequence, cache_dir: str | os.PathLike, progress: bool = True,
        data_fingerprint: str | None = None,
    ) -> "RetrievalIndex":
        """The cached P-VAE latents of ``records`` (the training split; :mod:`poclab.train.latent_cache`, the
        cache the SLT trained on), encoding only what the cache lacks. Needs a completer loaded from checkpoints."""
        if completer.pvae_path is None:
            raise CheckpointError("the latent cache is keyed by a P-VAE checkpoint file; load the completer from one")
        tokens = build_latent_cache(records, completer.pvae_path, completer.config, cache_dir, progress=progress,
                                    data_fingerprint=data_fingerprint)
        return cls(np.asarray(tokens, np.float32), tuple(str(r.id) for r in records))

    @classmethod
    def from_grids(
        cls, completer: Completer, shapes: Iterable[tuple[str, np.ndarray]], progress: bool = True
    ) -> "RetrievalIndex":
        """Encode every (id, (N, N, N) SDF) pair with the completer's P-VAE (all tiles, posterior means)."""
        ids, tokens = [], []
        for shape_id, sdf in tqdm(list(shapes), desc="retrieval index", disable=not progress):
            ids.append(str(shape_id))
            tokens.append(completer.encode_grid(sdf).numpy())
        if not tokens:
            raise DatasetError("no shapes to build the retrieval index from; build the training split first")
        return cls(np.stack(tokens).astype(np.float32), tuple(ids))

    def nearest(self, tokens: np.ndarray, mask: np.ndarray, exclude_id: str | None = None) -> int:
        """Index of the shape whose latents at the given tiles (``mask`` False) are nearest to ``tokens`` [T^3, D].

        ``exclude_id`` leaves that shape out (a query that is itself in the index must not retrieve itself).
        """
        return int(self.nearest_k(tokens, mask, 1, exclude_id)[0])

    def nearest_k(self, tokens: np.ndarray, mask: np.ndarray, k: int, exclude_id: str | None = None) -> np.ndarray:
        """Indices of the ``k`` shapes nearest at the given tiles, nearest first (ties: the lower index first);
        fewer when the index holds fewer shapes. ``exclude_id`` as in :meth:`nearest`."""
        tokens, mask = np.asarray(tokens, np.float32), np.asarray(mask, bool).reshape(-1)
        if tokens.shape != self.tokens.shape[1:]:
            raise ResolutionError(f"query tokens {tokens.shape} do not match the index's {self.tokens.shape[1:]}")
        given = ~mask
        distances = np.square(self.tokens[:, given] - tokens[given]).sum(axis=(1, 2))  # [S]
        if exclude_id is not None:
            distances[np.asarray(self.shape_ids) == str(exclude_id)] = np.inf
            if np.isinf(distances).all():
                raise DatasetError(f"the retrieval index holds no shape other than {exclude_id!r}")
        order = np.argsort(distances, kind="stable")[:k]  # stable: the first index on ties
        return order[np.isfinite(distances[order])]

    def paste(self, tokens: np.ndarray, mask: np.ndarray, exclude_id: str | None = None) -> tuple[np.ndarray, int]:
        """``tokens`` [T^3, D] with its unknown tiles replaced by the nearest shape's: -> (tokens, shape index)."""
        mask = np.asarray(mask, bool).reshape(-1)
        j = self.nearest(tokens, mask, exclude_id)
        pasted = np.array(tokens, dtype=np.float32, copy=True)
        pasted[mask] = self.tokens[j][mask]
        return pasted, j


def retrieval_k(
    completer: Completer, index: RetrievalIndex, sdf: np.ndarray, mask: np.ndarray, k: int,
    exclude_id: str | None = None,
) -> list[BaselineResult]:
    """The retrieval baseline's K candidates for one shape: the unknown tiles of each of the ``k`` training shapes
    nearest at the given tiles, pasted in turn ("retrieval best of K" keeps the one that scores best)."""
    mask = completer.check_mask(mask)
    tokens = completer.encode_grid(sdf, which=~mask).numpy()
    results = []
    for j in index.nearest_k(tokens, mask, k, exclude_id):
        pasted = np.array(tokens, dtype=np.float32, copy=True)
        pasted[mask] = index.tokens[j][mask]
        grid = completer.decode_keeping_given(torch.from_numpy(pasted), sdf, mask)
        results.append(BaselineResult(grid, surface_mesh(grid), index.shape_ids[j]))
    return results


def retrieval(
    completer: Completer, index: RetrievalIndex, sdf: np.ndarray, mask: np.ndarray, exclude_id: str | None = None
) -> BaselineResult:
    """The retrieval baseline for one shape: paste the nearest training shape's latents into the unknown tiles
    (never those of ``exclude_id``, the query's own id when it may be in the index)."""
    mask = completer.check_mask(mask)
    tokens = completer.encode_grid(sdf, which=~mask).numpy()
    pasted, j = index.paste(tokens, mask, exclude_id)
    grid = completer.decode_keeping_given(torch.from_numpy(pasted), sdf, mask)
    return BaselineResult(grid, surface_mesh(grid), index.shape_ids[j])
