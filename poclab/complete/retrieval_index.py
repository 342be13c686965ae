"""The P-VAE latents of a set of training shapes, searched at a query's given tiles.

:class:`RetrievalIndex` holds the tokens of every shape of a training split (the posterior means of all its tiles,
as the SLT and the sampler learned from them) and finds the shapes whose latents at the *given* tiles of a query
are nearest (the sum of squared L2 distances over the given tokens). Two methods use it: the retrieval baseline
(:mod:`poclab.evaluate.baselines`), which pastes the nearest shape's unknown tiles in, and the flow sampler's
neighbour starts (:mod:`poclab.complete.sampling`), which start samples from the nearest shapes' tokens.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from poclab.errors import CheckpointError, DatasetError, ResolutionError
from poclab.complete.completer import Completer
from poclab.train.latent_cache import build_latent_cache


@dataclass(frozen=True)
class RetrievalIndex:
    """P-VAE latents of the training shapes: ``tokens`` [S, T^3, D] float32 and one ``shape_ids`` entry per shape."""

    tokens: np.ndarray
    shape_ids: tuple[str, ...]
    data_fingerprint: str | None = None  # of the shapes it holds, when it was read from a data set's cache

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
        return cls(np.asarray(tokens, np.float32), tuple(str(r.id) for r in records), data_fingerprint)

    @classmethod
    def from_training_split(cls, completer: Completer, root: str | os.PathLike, progress: bool = True,
                            fix: str = "name a data set with training shapes") -> "RetrievalIndex":
        """The latents of the train split of the data set at ``root``, from its cache folder (the one
        ``poclab train slt`` fills, so the latents the SLT learned from are reused), encoding what it lacks.

        Raises:
            DatasetError: the train split holds no shapes; ``fix`` ends the message (what the caller should do).
        """
        from poclab.data.dataset import open_split
        from poclab.train.cache_keys import dataset_fingerprint

        records = list(open_split(root, "train", completer.config.resolution))
        if not records:
            raise DatasetError(f"the train split of {root} holds no shapes; {fix}")
        fingerprint = dataset_fingerprint(records)  # hashes every shape: once, for the cache key and the record
        return cls.from_latent_cache(completer, records, os.path.join(root, "cache"), progress, fingerprint)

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
