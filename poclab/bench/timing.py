"""Timing helpers of the benchmarks: medians of wall-clock and CPU time, and the deterministic benchmark shape."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from poclab.geometry.grid import cell_centers


def median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> float:
    """Median wall-clock time of ``fn()`` in milliseconds over ``repeats`` runs after ``warmup`` untimed runs."""
    return timed(fn, repeats, warmup)[0]


def timed(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> tuple[float, float]:
    """Medians of wall-clock and process CPU time (all threads) of ``fn()``, in milliseconds.

    On a machine shared with other work the wall time grows while the CPU time stays close to what the call costs,
    so both are reported.
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(max(1, repeats)):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(1000.0 * (time.perf_counter() - start))
        cpu.append(1000.0 * (time.process_time() - start_cpu))
    return round(statistics.median(wall), 3), round(statistics.median(cpu), 3)


def benchmark_shape(resolution: int) -> np.ndarray:
    """(N, N, N) float32 SDF of a sphere of radius 0.5 united with a box on top: a deterministic test shape."""
    c = cell_centers(resolution)
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    sphere = np.sqrt(x**2 + (y + 0.2) ** 2 + z**2) - 0.5
    q = np.abs(np.stack([x, y - 0.45, z])) - np.array([0.3, 0.2, 0.3])[:, None, None, None]
    box = np.linalg.norm(np.maximum(q, 0.0), axis=0) + np.minimum(q.max(axis=0), 0.0)
    return np.minimum(sphere, box).astype(np.float32)
