"""Graded exercises: check cells for the student notebooks of ``notebooks/exercises`` and the ``poclab grade``
runner.

A front end, like :mod:`poclab.cli` and :mod:`poclab.widgets`: the checkers compare a student's functions with
the library's own (``poclab.geometry``, ``poclab.models``). ``docs/exercises.md`` lists the exercises.

    from poclab.grading import check
    check("tile_untile", tile_grid, untile_grid)     # prints PASS tile_untile, or FAIL tile_untile: <why>
"""

from poclab.grading.checks import EXERCISES
from poclab.grading.exercise import MIME_TYPE, check, grade
from poclab.grading.result import CheckResult

__all__ = ["EXERCISES", "MIME_TYPE", "CheckResult", "check", "grade"]
