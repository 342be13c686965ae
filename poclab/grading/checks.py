"""The exercises: their names, the notebook each is in, the answers its check takes, and where its checker lives.

A check cell calls ``check(NAME, *answers)`` (:mod:`poclab.grading.exercise`); the checker is the function
``check_NAME`` of the module named here, imported on first use so that a notebook that only grades tiles never
imports torch. ``docs/exercises.md`` lists the same exercises with the mistakes each checker names.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Exercise:
    """One graded exercise: ``answers`` are the names of the functions the student writes, in check() order."""

    name: str
    notebook: str
    module: str
    answers: tuple[str, ...]

    def checker(self) -> Callable[..., None]:
        return getattr(importlib.import_module(f"poclab.grading.{self.module}"), f"check_{self.name}")


_TABLE = (
    # name, notebook (in notebooks/exercises/), checker module, the student's functions
    ("cell_centres", "ex01_tiles_and_masks", "checks_tiles", ("cell_centres",)),
    ("tile_untile", "ex01_tiles_and_masks", "checks_tiles", ("tile_grid", "untile_grid")),
    ("tile_units", "ex01_tiles_and_masks", "checks_tiles", ("to_tile_units",)),
    ("half_mask", "ex01_tiles_and_masks", "checks_masks", ("half_mask",)),
    ("oct_mask", "ex01_tiles_and_masks", "checks_masks", ("oct_mask",)),
    ("random_mask", "ex01_tiles_and_masks", "checks_masks", ("random_mask",)),
    ("known_empty", "ex01_tiles_and_masks", "checks_masks", ("known_empty",)),
    ("iou", "ex02_metrics", "checks_metrics", ("iou",)),
    ("chamfer", "ex02_metrics", "checks_metrics", ("chamfer",)),
    ("f_score", "ex02_metrics", "checks_metrics", ("f_score",)),
    ("hausdorff", "ex02_metrics", "checks_metrics", ("hausdorff", "uhd")),
    ("normal_consistency", "ex02_metrics", "checks_metrics", ("normal_consistency",)),
    ("positional_encoding", "ex03_models", "checks_models", ("positional_encoding",)),
    ("mask_tokens", "ex03_models", "checks_models", ("mask_tokens",)),
    ("slt_loss", "ex03_models", "checks_models", ("slt_loss",)),
    ("autodecoder_step", "ex04_refinement_and_meshes", "checks_models", ("autodecoder_step",)),
    ("sphere_sdf", "ex04_refinement_and_meshes", "checks_meshes", ("sphere_sdf",)),
    ("marching_cubes", "ex04_refinement_and_meshes", "checks_meshes", ("marching_cubes",)),
)

EXERCISES: dict[str, Exercise] = {row[0]: Exercise(*row) for row in _TABLE}
