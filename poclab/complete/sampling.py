"""Sampled completions: K plausible shapes for one partial input, beside the SLT's one mean completion.

:class:`SampledCompleter` has the completer's path with the SLT's single pass replaced by the flow sampler
(:mod:`poclab.models.sampler`): encode the given tiles with the P-VAE, draw the unknown tokens K times, decode each
draw's unknown tiles (the given ones keep the input's SDF, as the completer's default ``keep_given="sdf"`` does)
and run marching cubes. Every sample commits to one completion: a part whose place the given tiles leave open is
put somewhere, not averaged away.

Sample k of seed s is drawn from its own generator (:func:`sample_seed`), so sample 0 of ``k=5`` is the sample of
``k=1`` (to float rounding: another batch size sums in another order), and the same seed and K give the same
bytes. The draws of one call run as one batch through the sampler (sample 0 in a batch of its own). Every setting
named below is a field of :class:`~poclab.complete.sampling_settings.SamplingSettings`.

**Sample 0 starts from the SLT's mean.** Sample 0 is the one completion a user who asks for one gets, and the one
the one-sample rows of ``poclab evaluate`` score. It begins at flow time ``mean_time`` on the straight path from its
noise to the SLT's prediction (one SLT pass; the same SDEdit start as neighbour starts, below) and takes
``first_steps`` Euler steps from there, with its noise scaled by ``first_temperature`` (lower than the others':
it is the one answer, not one of several). The mean says where the parts most likely are, the flow commits to one
completion near it: on the bimodal toy problem (:mod:`poclab.train.bimodal_toy`) such a start still lands on a
mode, not between them (``tests/test_sampler.py``). A free draw from noise alone strays further: where the given
tiles say little, its parts can land anywhere (what each costs, task by task: the model card, "Sample 0 from the
SLT's mean"). ``mean_time=0`` makes sample 0 a draw from noise alone, with ``steps`` and ``temperature`` like the
others.

**Spread samples.** Independent draws can repeat one another: where a part's place is open, all K may put it in the
same place or all leave it out. For K > 1 the completer therefore draws ``oversample`` x K candidates and keeps K of
them by greedy farthest-point selection in token space (:func:`farthest_point_selection`): sample 0, then
each time the candidate farthest from those kept. Each kept sample is still one draw of the sampler, and sample 0
is the same as without the selection; the K differ more from one another than K independent draws (what that does
to the best of K: the model card, "Spread samples"). The truth plays no part in the choice.

**Neighbour starts.** Given the P-VAE latents of a set of training shapes (a
:class:`~poclab.complete.retrieval_index.RetrievalIndex`, ``neighbours=``), samples 1 to K - 1 start instead from
the K - 1 training shapes nearest at the given tiles, nearest first: the flow begins at time ``neighbour_time`` on
the straight path from the sample's noise to that shape's tokens (SDEdit, Meng et al. 2022;
:meth:`~poclab.models.sampler.FlowSampler.sample`) and carries it to a completion of this input. Sample 0 is still
the same as without neighbours. A retrieved shape brings whole parts where the given tiles
leave their place open; the flow fits it to the given tiles. The truth plays no part here either: only the given
tiles choose the neighbours (what this does to the best of K: the model card, "Neighbour starts").
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from poclab.errors import ConfigError
from poclab.complete.completer import (
    CompletionResult, Completer, check_model_output, checkpoint_path, load_slt_over, _ms,
)
from poclab.complete.retrieval_index import RetrievalIndex
from poclab.complete.shape_input import check_grid, surface_mesh
from poclab.models.masks import task_mask
from poclab.complete.sampling_settings import SamplingSettings
from poclab.models.sampler import FlowSampler, sample_noise

# What one sample holds while the others are drawn: the completed grid (float32) and about as much again for its
# mesh and the decoder's tiles; the memory check of :func:`check_sample_count` uses it.
BYTES_PER_SAMPLE_PER_VOXEL = 12


def sample_seed(seed: int, index: int) -> int:
    """The seed of sample ``index`` of a call seeded ``seed`` (an independent stream per pair)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0])


def available_memory() -> int | None:
    """Bytes of memory free for new allocations (Linux, macOS), or None where the system does not say."""
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_sample_count(k, resolution: int, free: int | None = None) -> int:
    """``k`` as an int, or ConfigError when it is not a positive integer or the samples would not fit in memory."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ConfigError(f"the number of samples must be a positive integer, got {k!r}; ask for --samples 1 or more")
    free = available_memory() if free is None else free
    need = int(k) * BYTES_PER_SAMPLE_PER_VOXEL * resolution**3
    if free is not None and need > free // 2:
        most = max(1, (free // 2) // (BYTES_PER_SAMPLE_PER_VOXEL * resolution**3))
        raise ConfigError(f"{k} samples at {resolution}^3 need about {need / 2**30:.1f} GiB, more than half of the "
                          f"{free / 2**30:.1f} GiB free; ask for at most {most} samples")
    return int(k)


def farthest_point_selection(features: torch.Tensor, k: int) -> list[int]:
    """Indices of ``k`` of the M rows of ``features`` [M, F], spread out: row 0 first, then each time the row whose
    Euclidean distance to the nearest row kept so far is largest (the greedy max-min rule of Gonzalez, 1985; the
    lowest index on ties; a row is never kept twice, so identical rows give 0, 1, 2, ...). ``k`` must be at most M."""
    m = features.shape[0]
    if not 1 <= k <= m:
        raise ConfigError(f"cannot keep {k} of {m} candidates; ask for between 1 and {m}")
    flat = features.reshape(m, -1).double()  # double: the distances of near-identical draws stay ordered
    chosen = [0]
    nearest = torch.linalg.vector_norm(flat - flat[0], dim=1)  # [M] distance to the nearest kept row
    for _ in range(k - 1):
        nearest[chosen] = -1.0  # kept rows are out of the running, even where every distance is 0
        nxt = int(torch.argmax(nearest))  # argmax returns the first maximum: the lowest index on ties
        chosen.append(nxt)
        nearest = torch.minimum(nearest, torch.linalg.vector_norm(flat - flat[nxt], dim=1))
    return chosen


@dataclass(frozen=True)
class SampleSet:
    """K sampled completions of one input.

    Attributes:
        samples: one :class:`~poclab.complete.completer.CompletionResult` per sample, in sample order (its
            ``timings`` hold the sample's own marching cubes; the other stages run for all samples at once).
        tokens: [K, T^3, D] the sampled tokens (the given ones are the encoder means of the input's tiles).
        seeds: the seed of each sample (:func:`sample_seed`; with oversampling, the kept candidates' seeds).
        starts: per sample, the id of the training shape it started from (neighbour starts), or None (sample 0,
            which starts from the SLT's mean, and draws from noise alone).
        timings: milliseconds: ``encode``, ``sample`` (the token generation of all candidates and the selection),
            ``decode`` (all K in one decoder batch), ``marching_cubes`` (summed over the samples) and ``total``.
    """

    samples: tuple[CompletionResult, ...]
    tokens: torch.Tensor
    seeds: tuple[int, ...]
    timings: dict[str, float]
    starts: tuple[str | None, ...] = ()


class SampledCompleter:
    """A completer's P-VAE and grid with a flow sampler in place of the SLT's pass.

    Args:
        completer: supplies the P-VAE, the configuration and the input checks; its SLT gives the mean completion
            to compare the samples with (``sampled.completer.complete(sdf, mask)``) and sample 0's start.
        sampler: a trained :class:`~poclab.models.sampler.FlowSampler` over that P-VAE's tokens.
        settings: how the samples are drawn (:class:`~poclab.complete.sampling_settings.SamplingSettings`: steps,
            temperatures, oversampling, start times).
        neighbours: the latents of training shapes for neighbour starts (the module docstring), or None. With
            them, K samples are K draws (``settings.oversample`` does not apply).
    """

    def __init__(self, completer: Completer, sampler: FlowSampler, settings: SamplingSettings = SamplingSettings(),
                 neighbours: RetrievalIndex | None = None) -> None:
        if not isinstance(settings, SamplingSettings):
            raise ConfigError(f"settings must be a SamplingSettings, got {type(settings).__name__}; build one with "
                              "SamplingSettings(steps=..., temperature=...)")
        self.completer = completer
        self.sampler = sampler.eval()
        self.config = completer.config
        self.settings = settings
        self.neighbours = neighbours

    def candidate_count(self, k: int) -> int:
        """How many draws :meth:`sample` makes for ``k`` samples: ``oversample`` x K, or one for K = 1 (K with
        neighbour starts)."""
        return k * self.settings.oversample if k > 1 and self.neighbours is None else k

    def with_neighbours(self, neighbours: RetrievalIndex | None) -> "SampledCompleter":
        """The same models and settings, with ``neighbours`` for neighbour starts (None: without them)."""
        return SampledCompleter(self.completer, self.sampler, self.settings, neighbours)

    def report(self) -> dict:
        """How the samples are drawn, as the reports record it (:meth:`SamplingSettings.report`, with the number of
        training shapes of the neighbour starts)."""
        return self.settings.report(None if self.neighbours is None else len(self.neighbours.shape_ids))

    @classmethod
    def from_checkpoints(cls, pvae_path: str | Path | None = None, sampler_path: str | Path | None = None,
                         slt_path: str | Path | None = None, preset: str | None = None,
                         settings: SamplingSettings = SamplingSettings(),
                         neighbours: RetrievalIndex | None = None) -> "SampledCompleter":
        """Load the P-VAE, the sampler and the SLT (the shipped tiny ones when a path is None).

        Raises:
            CheckpointError: as :meth:`Completer.from_checkpoints`, for the sampler file as for the SLT's.
        """
        return cls.over(Completer.from_checkpoints(pvae_path, slt_path, preset), sampler_path, settings, neighbours)

    @classmethod
    def over(cls, completer: Completer, sampler_path: str | Path | None = None,
             settings: SamplingSettings = SamplingSettings(),
             neighbours: RetrievalIndex | None = None) -> "SampledCompleter":
        """The sampler at ``sampler_path`` (None: the shipped one) over a loaded ``completer``'s P-VAE.

        Raises:
            CheckpointError: the file is missing or damaged, or the sampler was trained over another P-VAE.
        """
        sampler = load_slt_over(completer.config, completer.pvae_path, checkpoint_path(sampler_path, "sampler"),
                                kind="sampler")
        return cls(completer, sampler.model, settings, neighbours)

    @torch.no_grad()
    def sample_tokens(self, tokens: torch.Tensor, mask: np.ndarray, seeds: list[int],
                      starts: torch.Tensor | None = None) -> torch.Tensor:
        """Tokens [T^3, D] (read at the given tiles) and mask (T^3,) -> [len(seeds), T^3, D] sampled tokens.

        Sample 0 starts from the SLT's mean at ``settings.mean_time``, at ``settings.first_temperature`` (from
        noise alone, at ``settings.temperature``, when the time is 0); ``starts``
        [len(seeds) - 1, T^3, D]: the neighbours' tokens that samples 1, 2, ... start from, at
        ``settings.neighbour_time`` (without them, those are draws from noise alone).
        """
        k, (t, d), s = len(seeds), tokens.shape, self.settings
        mask_t = torch.from_numpy(np.asarray(mask, bool))[None].expand(k, t)  # [K, T^3]
        noise = sample_noise(seeds, (t, d))  # [K, T^3, D]
        others_time = 0.0 if starts is None else s.neighbour_time  # where samples 1, 2, ... begin
        if not s.first_from_mean:  # sample 0 a draw from noise too: all K in one batch
            start, start_time = None, 0.0
            if starts is not None:
                start = torch.cat([torch.zeros_like(starts[:1]), starts])  # [K, T^3, D]; row 0 unused at t0 = 0
                start_time = torch.tensor([0.0] + [others_time] * (k - 1))
            return self.sampler.sample(tokens[None].expand(k, t, d), mask_t, noise, s.steps, s.temperature,
                                       start, start_time)
        mean = self.completer.predict_tokens(tokens, mask)  # [T^3, D], the SLT's one pass
        first = self.sampler.sample(tokens[None], mask_t[:1], noise[:1], s.first_steps, s.first_temperature,
                                    mean[None], s.mean_time)  # [1, T^3, D]
        if k == 1:
            return first
        others = self.sampler.sample(tokens[None].expand(k - 1, t, d), mask_t[1:], noise[1:], s.steps,
                                     s.temperature, starts, others_time)  # [K - 1, T^3, D]
        return torch.cat([first, others])

    def sample(self, sdf: np.ndarray, mask: np.ndarray, k: int = 5, seed: int = 0,
               exclude_id: str | None = None) -> SampleSet:
        """K completions of ``sdf`` from its given tiles (``mask`` False), each its own draw (for K > 1, K spread
        ones of ``oversample`` x K draws: the module docstring).

        Args:
            sdf: (N, N, N) SDF in cube units; only the given tiles are read.
            mask: (T^3,) or (T, T, T) bool, True = unknown.
            k: how many samples.
            seed: the seed of the draws; the same seed gives the same samples, bit for bit.
            exclude_id: with neighbour starts, a training shape never to start from (the input's own id, when
                the input may be one of them).

        Raises:
            ResolutionError, MaskError: as :meth:`Completer.complete`.
            ConfigError: ``k`` is not a positive integer, K grids would not fit in memory, or the neighbours
                hold fewer than K - 1 shapes.
        """
        start = time.perf_counter()
        k = check_sample_count(k, self.config.resolution)
        sdf = check_grid(sdf, self.config.resolution)
        mask = self.completer.check_mask(mask)
        notes = self.completer.input_notes(sdf, mask)
        timings = {"encode": 0.0, "sample": 0.0, "decode": 0.0, "marching_cubes": 0.0}
        t0 = time.perf_counter()
        given = self.completer.encode_grid(sdf, which=~mask)  # [T^3, D], zeros at the unknown tiles
        timings["encode"] = _ms(time.perf_counter() - t0)
        t0 = time.perf_counter()
        seeds = [sample_seed(seed, i) for i in range(self.candidate_count(k))]
        starts = (None,) * k
        if self.neighbours is not None and k > 1:
            nearest = self.neighbours.nearest_k(given.numpy(), mask, k - 1, exclude_id)  # chosen by the given tiles
            if len(nearest) < k - 1:
                raise ConfigError(f"{k} samples start K - 1 = {k - 1} of them from neighbours, but the neighbours "
                                  f"hold {len(nearest)} other shapes; ask for at most {len(nearest) + 1} samples")
            starts = (None, *(self.neighbours.shape_ids[j] for j in nearest))
            tokens = self.sample_tokens(given, mask, seeds, torch.from_numpy(self.neighbours.tokens[nearest]))
        else:
            tokens = self.sample_tokens(given, mask, seeds)  # [K * oversample, T^3, D]
        if len(seeds) > k:  # keep K spread candidates, judged at the unknown tokens only
            keep = farthest_point_selection(tokens[:, torch.from_numpy(mask)], k)
            tokens, seeds = tokens[keep], [seeds[i] for i in keep]  # [K, T^3, D]
        timings["sample"] = _ms(time.perf_counter() - t0)
        t0 = time.perf_counter()
        grids = self._decode_unknown(tokens, sdf, mask)  # K (N, N, N) grids
        timings["decode"] = _ms(time.perf_counter() - t0)
        samples = []
        for grid in grids:
            check_model_output(grid, self.completer.pvae_path)
            t0 = time.perf_counter()
            mesh = surface_mesh(grid)
            own = {"marching_cubes": _ms(time.perf_counter() - t0)}
            timings["marching_cubes"] += own["marching_cubes"]
            warnings = tuple(notes) + (("the completed SDF has no zero crossing: the mesh is empty",)
                                       if len(mesh.faces) == 0 else ())
            samples.append(CompletionResult(grid, mesh, mask, tuple(int(i) for i in np.flatnonzero(~mask)),
                                            own, warnings))
        timings = {key: round(value, 3) for key, value in timings.items()}
        timings["total"] = _ms(time.perf_counter() - start)
        return SampleSet(tuple(samples), tokens, tuple(seeds), timings, starts)

    def _decode_unknown(self, tokens: torch.Tensor, sdf: np.ndarray, mask: np.ndarray) -> list[np.ndarray]:
        """[K, T^3, D] tokens -> K grids: ``sdf`` with its unknown tiles decoded, all K in one decoder batch."""
        if not mask.any():
            return [np.asarray(sdf, np.float32).copy() for _ in tokens]
        unknown = tokens[:, torch.from_numpy(mask)]  # [K, M, D]
        p = self.config.tile_size
        decoded = self.completer.pvae.decode_tokens(unknown.reshape(-1, unknown.shape[-1])).numpy()
        decoded = decoded.reshape(len(tokens), -1, p, p, p)  # [K, M, p, p, p], tile-normalized
        return [self.completer.paste_unknown(tiles, sdf, mask) for tiles in decoded]

    def sample_task(self, sdf: np.ndarray, task: str, k: int = 5, seed: int = 0, mask_seed: int = 0) -> SampleSet:
        """:meth:`sample` for an evaluation task's mask (``half``, ``oct``, ``r25``, ``r50``, ``r75``)."""
        return self.sample(sdf, task_mask(task, self.config.tiles_per_axis, mask_seed), k, seed)

