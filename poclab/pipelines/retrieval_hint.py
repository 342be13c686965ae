"""Retrieval hints for an SLT with ``config.retrieval_hint`` (not the paper's; :class:`poclab.models.slt.SLT`).

A hint is the whole token grid of the training shape that the retrieval baseline would pick
(:class:`poclab.pipelines.baselines.RetrievalIndex`: the least sum of squared L2 distances over the *given* tiles'
latents). At completion time it comes from that index itself, so the hint is exactly the baseline's pick; in
training, from :class:`TrainingHints`, the same rule for a batch at once over the training latents, each shape
leaving itself out (leave-one-out: at test time the query is never among the shapes searched, so in training it
must not be either, or the model would learn to copy a hint that is the answer).

With probability ``drop`` an example gets no hint (all zeros, which the SLT reads as none): the same weights then
also complete without a retrieval index, as the plain SLT does.
"""

from __future__ import annotations

import numpy as np
import torch

from poclab.errors import DatasetError


class TrainingHints:
    """Leave-one-out retrieval over the training latents ``bank`` [S, T, D] float32, for batches of its own rows.

    The distance of query b to shape s is ``sum_t g[b, t] * |Z[s, t] - z[b, t]|^2`` over the given tiles
    (``g = ~mask``), computed as ``g @ |Z|^2 - 2 (g z) . Z + const_b``: one [S, T*D] x [T*D, B] product per batch
    instead of a [B, S, T, D] difference. The expansion runs on latents minus the bank's mean per tile and channel,
    which leaves every distance as it is: its float32 rounding grows with the latents' size, not with their
    distances, and latents that share a large offset (the far-field tiles that most shapes have in common) would
    otherwise reorder shapes that are not near ties. What is left can reorder only near ties, whose hint is then an
    equally near shape.
    """

    def __init__(self, bank: torch.Tensor, drop: float = 0.25) -> None:
        if bank.ndim != 3 or len(bank) < 2:
            raise DatasetError(f"retrieval hints need at least 2 training shapes [S, T, D], got {tuple(bank.shape)}")
        if not 0 <= drop <= 1:
            raise DatasetError(f"the hint drop probability must lie in [0, 1], got {drop}")
        self.bank = bank.float().contiguous()  # [S, T, D], what the hints are copied from
        self.centered = self.bank - self.bank.mean(dim=0, keepdim=True)  # [S, T, D], what the search runs on
        self.flat = self.centered.flatten(1)  # [S, T*D], a view
        self.square_norms = self.centered.square().sum(dim=-1)  # [S, T]
        self.drop = drop

    def nearest(self, rows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """[B] indices into the bank: for each query row ``rows[b]`` under ``mask[b]`` [T] (True = unknown), the
        other shape whose given tiles are nearest."""
        queries = self.centered[rows]  # [B, T, D]
        given = (~mask).to(queries.dtype)  # [B, T]
        distances = given @ self.square_norms.T  # [B, S]
        # [S, T*D] x [T*D, B], then transposed: several times faster on a CPU than [B, T*D] x [T*D, S]
        distances -= 2 * (self.flat @ (queries * given[..., None]).flatten(1).T).T  # [B, S]
        distances[torch.arange(len(rows)), rows] = torch.inf  # never the query itself
        return distances.argmin(dim=1)  # [B]

    def hints(self, rows: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """[B, T, D] hints for ``rows`` under ``mask`` [B, T]; a ``drop`` share of them, drawn by ``rng``, zero."""
        hints = self.bank[self.nearest(rows, mask)].clone()  # [B, T, D]
        dropped = torch.from_numpy(rng.random(len(rows)) < self.drop)  # [B]
        hints[dropped] = 0
        return hints


def index_hint(index, tokens: np.ndarray, mask: np.ndarray, exclude_id: str | None = None) -> torch.Tensor:
    """The hint for one query at completion time: the tokens [T, D] of the shape that ``index``
    (a :class:`~poclab.pipelines.baselines.RetrievalIndex`) retrieves for ``tokens`` [T, D] under ``mask`` (T,),
    never the shape ``exclude_id``: the retrieval baseline's pick for the same query."""
    return torch.from_numpy(np.array(index.tokens[index.nearest(tokens, mask, exclude_id)], np.float32))
