"""The call a check cell makes: ``check("tile_untile", tile_grid, untile_grid)``.

It runs the exercise's checker on the student's functions and shows one line, ``PASS tile_untile`` or
``FAIL tile_untile: <what is wrong>``. In a Jupyter kernel the line is a display output that also carries the result
as JSON under :data:`MIME_TYPE`, which ``poclab grade`` reads back from the executed notebook; a notebook shows
only the line. Whatever the student's code does (a stub that still raises NotImplementedError, an IndexError, a
wrong shape) the cell ends normally, so a notebook always runs to its end and every exercise gets a grade.
"""

from __future__ import annotations

import os
import sys
import traceback
import warnings

import numpy as np

from poclab.grading.checks import EXERCISES
from poclab.grading.result import CheckResult, Mistake

MIME_TYPE = "application/vnd.poclab.grade+json"
_GRADING = os.path.dirname(os.path.abspath(__file__))
_LIBRARY = os.path.dirname(_GRADING)


def grade(name: str, *answers) -> CheckResult:
    """Grade one exercise without printing anything: -> :class:`CheckResult`."""
    exercise = EXERCISES.get(name)
    if exercise is None:
        return CheckResult(name, False, f"unknown exercise {name!r}; the exercises are {', '.join(EXERCISES)}")
    if len(answers) != len(exercise.answers):
        wanted = ", ".join(exercise.answers)
        return CheckResult(name, False, f"check({name!r}, ...) takes {len(exercise.answers)} answer(s), "
                                        f"({wanted}); got {len(answers)}")
    checker = exercise.checker()
    try:
        # Students' numpy code may divide by zero on the way to a wrong answer; the message says so, not a warning.
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            checker(*answers)
    except Mistake as mistake:
        return CheckResult(name, False, str(mistake))
    except NotImplementedError as exc:
        return CheckResult(name, False, f"not done yet: fill in {_where(exc) or ' and '.join(exercise.answers)}")
    except Exception as exc:  # noqa: BLE001 -- any error in the student's code is a grade, in one line
        return CheckResult(name, False, _describe(exc))
    return CheckResult(name, True, "pass")


def check(name: str, *answers) -> None:
    """Grade one exercise and show ``PASS name`` or ``FAIL name: message`` (one line, no traceback)."""
    result = grade(name, *answers)
    shell = _kernel_shell()
    if shell is None:
        print(result.line())
        return
    from IPython.display import display

    display({"text/plain": result.line(), MIME_TYPE: result.to_dict()}, raw=True)


def _kernel_shell():
    """The IPython shell of a Jupyter kernel, or None (plain Python, a terminal IPython)."""
    ipython = sys.modules.get("IPython")
    shell = ipython.get_ipython() if ipython is not None else None
    return shell if shell is not None and getattr(shell, "kernel", None) is not None else None


def _student_frames(exc: BaseException) -> list[traceback.FrameSummary]:
    """The traceback's frames outside poclab and outside installed packages: the student's own code."""
    frames = traceback.extract_tb(exc.__traceback__)
    return [f for f in frames if not f.filename.startswith((_LIBRARY, sys.prefix, sys.base_prefix))]


def _where(exc: BaseException) -> str:
    """The name of the student's function that raised ``exc`` (the deepest one), or ''."""
    frames = _student_frames(exc)
    return frames[-1].name if frames else ""


def _describe(exc: BaseException) -> str:
    """One line: what was raised, with its first message line, and in which of the student's functions."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if len(text) > 200:
        text = text[:197] + "..."
    where = _where(exc)
    place = f" in {where}" if where and where != "<module>" else ""
    return f"your code raised {type(exc).__name__}{place}" + (f": {text}" if text else "")
