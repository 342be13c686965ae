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

from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from poclab.complete.completer import Completer
from poclab.complete.retrieval_index import RetrievalIndex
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
