"""``poclab bench`` (model, sampler part): latency of sampled completions with the flow sampler.

On the Half task of the benchmark shape (:func:`poclab.bench.timing.benchmark_shape`), median milliseconds of wall
clock with the process CPU time beside it:

- ``sample_tokens_1``: the token generation of one sample, the given tokens already encoded: sample 0, so the
  SLT's pass for its start and its Euler steps from there (:meth:`SampledCompleter.sample_tokens`);
- ``sample_tokens_5``: the same for five samples (sample 0, then four draws from noise in one batch);
- ``five_samples_end_to_end``: one :meth:`~poclab.complete.sampling.SampledCompleter.sample` call with K = 5, from
  the SDF grid to five meshes (encode, the generation of 5 x ``oversample`` candidates and the choice of five
  spread ones, the decode of the five samples' unknown tiles, marching cubes);
- ``five_samples_neighbour_starts`` (when neighbours are given): the same call with neighbour starts, which draws
  five candidates, four of them from the training shapes nearest at the given tiles (their search included).

Targets on 2 CPU cores: one sample's tokens within 100 ms, five samples end to end within 1 s.
"""

from __future__ import annotations

from typing import Any

from poclab.bench.timing import benchmark_shape, timed
from poclab.complete.retrieval_index import RetrievalIndex
from poclab.complete.sampling import SampledCompleter, sample_seed
from poclab.models.masks import task_mask

TARGET_SAMPLE_TOKENS_MS = 100.0
TARGET_FIVE_SAMPLES_MS = 1000.0


def bench_sampler(sampled: SampledCompleter, repeats: int,
                  neighbours: RetrievalIndex | None = None) -> dict[str, Any]:
    """The timings of the module docstring for ``sampled`` (and with ``neighbours``), in milliseconds."""
    config = sampled.config
    sdf = benchmark_shape(config.resolution)
    mask = task_mask("half", config.tiles_per_axis)
    given = sampled.completer.encode_grid(sdf, which=~mask)
    measured = {
        "sample_tokens_1": timed(lambda: sampled.sample_tokens(given, mask, [sample_seed(0, 0)]), repeats),
        "sample_tokens_5": timed(lambda: sampled.sample_tokens(given, mask, [sample_seed(0, i) for i in range(5)]),
                                 repeats),
        "five_samples_end_to_end": timed(lambda: sampled.sample(sdf, mask, 5, seed=0), repeats),
    }
    targets = {"sample_tokens_1": TARGET_SAMPLE_TOKENS_MS, "five_samples_end_to_end": TARGET_FIVE_SAMPLES_MS}
    if neighbours is not None:
        started = sampled.with_neighbours(neighbours)
        measured["five_samples_neighbour_starts"] = timed(lambda: started.sample(sdf, mask, 5, seed=0), repeats)
        targets["five_samples_neighbour_starts"] = TARGET_FIVE_SAMPLES_MS
    stages = {name: wall for name, (wall, _) in measured.items()}
    return {
        "steps": sampled.settings.steps,
        "oversample": sampled.settings.oversample,
        "median_ms": stages,
        "median_cpu_ms": {name: cpu for name, (_, cpu) in measured.items()},
        "targets_ms": targets,
        "meets_targets": {name: stages[name] <= target for name, target in targets.items()},
    }


def format_sampler(report: dict[str, Any]) -> list[str]:
    """Lines for the terminal summary."""
    lines = [f"flow sampler ({report['steps']} Euler steps per sample, {report['oversample']} candidates per kept "
             "sample), Half task, median ms:"]
    for name, value in report["median_ms"].items():
        target = report["targets_ms"].get(name)
        verdict = "" if target is None else f"  (target <= {target:g}: {'ok' if value <= target else 'MISSED'})"
        lines.append(f"  {name:<24}{value:>10.3f}  cpu {report['median_cpu_ms'][name]:10.3f}{verdict}")
    return lines
