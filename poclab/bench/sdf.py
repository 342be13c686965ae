"""Timing of :func:`poclab.geometry.sdf.mesh_to_sdf` (``winding`` sign) on a ~50k-face mesh at 64^3 and 128^3.

The mesh is the Stanford bunny of the real-mesh set (56,172 faces) when pymeshlab is installed, else a bumped UV
sphere of 51,072 faces. Per resolution, the median over ``repeats`` runs of:

- ``total_s``: ``mesh_to_sdf`` from a plain mesh, search-tree construction included (what ``poclab sdf`` pays);
- ``distance_s``: the exact unsigned distances alone, trees prebuilt (``backend``: fcpw where installed, else
  libigl; :class:`poclab.geometry.sdf.MeshDistance`);
- ``winding_everywhere_s``: the fast winding number at every grid point, for comparison with the sparse sign
  evaluation ``mesh_to_sdf`` does on watertight meshes (its cost is ``total_s - distance_s - build_s``).

Wall-clock seconds; ``total_cpu_s`` adds the CPU seconds of all threads (libigl uses every core), which other
processes on a busy machine do not inflate. The load average is reported too.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any, Callable

import numpy as np
import trimesh

from poclab.errors import MeshError
from poclab.geometry.grid import grid_points
from poclab.geometry.mesh_io import normalize_mesh
from poclab.geometry.sdf import MeshDistance, mesh_to_sdf

# Targets of the project's speed requirement, seconds on 2 cores.
TARGETS_S = {64: 1.0, 128: 8.0}


def benchmark_mesh() -> tuple[str, trimesh.Trimesh]:
    """(name, mesh in cube coordinates) of about 50k faces: the real bunny if available, else a bumped sphere."""
    from poclab.data.real_meshes import load_real_mesh

    try:
        return "bunny", load_real_mesh("bunny")
    except MeshError:
        sphere = trimesh.creation.uv_sphere(radius=1.0, count=[113, 113])
        v = sphere.vertices
        bumps = 1.0 + 0.1 * np.sin(5.0 * v[:, 0]) * np.cos(4.0 * v[:, 1]) * np.sin(3.0 * v[:, 2])
        mesh, _ = normalize_mesh(trimesh.Trimesh(v * bumps[:, None], sphere.faces, process=False))
        return "bumped-sphere", mesh


def _median_s(fn: Callable[[], Any], repeats: int) -> float:
    return _median_wall_and_cpu_s(fn, repeats)[0]


def _median_wall_and_cpu_s(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """Median wall-clock and median process CPU seconds (all threads) of ``fn()`` over ``repeats`` runs."""
    wall, cpu = [], []
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


def run_sdf_benchmark(resolutions: tuple[int, ...] = (64, 128), repeats: int = 3) -> dict[str, Any]:
    """Time the SDF of :func:`benchmark_mesh` at each resolution; returns a JSON-ready dict (module docstring)."""
    name, mesh = benchmark_mesh()
    distance = MeshDistance(mesh)
    report: dict[str, Any] = {
        "mesh": name,
        "faces": int(len(mesh.faces)),
        "backend": distance.backend,
        "cpus": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "repeats": repeats,
        "build_s": round(_median_s(lambda: MeshDistance(mesh), repeats), 4),
        "resolutions": {},
    }
    for n in resolutions:
        points = grid_points(n)
        total_wall, total_cpu = _median_wall_and_cpu_s(lambda: mesh_to_sdf(mesh, n), repeats)
        report["resolutions"][str(n)] = {
            "total_s": round(total_wall, 4),
            "total_cpu_s": round(total_cpu, 4),
            "distance_s": round(_median_s(lambda: distance.unsigned(points), repeats), 4),
            "winding_everywhere_s": round(_median_s(lambda: distance.winding(points), repeats), 4),
            "target_s": TARGETS_S.get(n),
        }
    report["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    return report


def format_report(report: dict[str, Any]) -> str:
    """Human-readable lines of a :func:`run_sdf_benchmark` report."""
    lines = [
        f"mesh_to_sdf (winding, {report['backend']} distances) on {report['mesh']} ({report['faces']} faces), "
        f"{report['cpus']} CPUs, "
        f"median of {report['repeats']}, load {report['load_average_1min']}->{report['load_average_1min_after']}",
        f"  build search trees: {report['build_s']:.3f} s",
    ]
    for n, row in report["resolutions"].items():
        target = f" (target {row['target_s']:g} s)" if row["target_s"] else ""
        lines.append(
            f"  {n}^3: total {row['total_s']:.3f} s{target} ({row['total_cpu_s']:.3f} CPU s); distance alone {row['distance_s']:.3f} s; "
            f"winding at every point would cost {row['winding_everywhere_s']:.3f} s"
        )
    return "\n".join(lines)
