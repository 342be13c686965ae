"""Execute a filled-in exercise notebook and collect its grades (``poclab grade``).

The notebook runs top to bottom in a fresh kernel, in its own directory, with nbclient (as
``tools/run_notebooks.py`` runs the course notebooks), and is not written back. Its exercises are the
``check("NAME", ...)`` calls in its code cells, in order; each gets the result its check cell displayed
(:data:`poclab.grading.exercise.MIME_TYPE`). An exercise whose check cell never showed a result (the cell raised
before check() ran, or the notebook stopped) fails with what happened instead.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from poclab.errors import PoclabError
from poclab.grading.result import CheckResult

# check("name", ...) or check('name', ...) at the start of a statement
CHECK_CALL = re.compile(r"""^\s*check\(\s*["']([A-Za-z0-9_]+)["']""", re.MULTILINE)
INSTALL = 'pip install -e ".[lab]"'
DEFAULT_TIMEOUT = 120


def exercises_in(notebook) -> list[tuple[str, int]]:
    """(name, cell index) of each exercise checked in ``notebook``, first check of each name, in order."""
    found: dict[str, int] = {}
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type == "code":
            for name in CHECK_CALL.findall(cell.source):
                found.setdefault(name, index)
    return list(found.items())


def read_notebook(path: Path):
    """The notebook at ``path`` (nbformat 4); PoclabError for a missing file or one that is not a notebook."""
    nbformat = _require("nbformat")
    path = Path(path)
    if not path.exists():
        raise PoclabError(f"{path} does not exist; give the path of a notebook, e.g. "
                          "notebooks/exercises/ex01_tiles_and_masks.ipynb")
    if not path.is_file():
        raise PoclabError(f"{path} is a directory; give one notebook (.ipynb) inside it")
    try:
        notebook = nbformat.read(path, as_version=4)
    except Exception as exc:  # noqa: BLE001 -- invalid JSON, not a notebook, undecodable bytes: all one answer
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PoclabError(f"{path} is not a Jupyter notebook ({reason[:120]}); give an .ipynb file") from None
    if not hasattr(notebook, "cells"):
        raise PoclabError(f"{path} is not a Jupyter notebook (it has no cells); give an .ipynb file")
    return notebook


def grade_notebook(path: Path, timeout: int = DEFAULT_TIMEOUT, kernel: str = "python3") -> list[CheckResult]:
    """Execute the notebook at ``path`` and return one :class:`CheckResult` per exercise, in notebook order.

    ``timeout`` is the most seconds one cell may run. Raises PoclabError for input that cannot be graded: a missing
    file, not a notebook, a notebook with no exercise, a kernel that cannot start.
    """
    path = Path(path)
    notebook = read_notebook(path)
    exercises = exercises_in(notebook)
    if not exercises:
        raise PoclabError(f"{path} holds no exercise (no check(\"NAME\", ...) call in a code cell); grade a "
                          "notebook of notebooks/exercises/")
    stopped = _execute(notebook, path.resolve().parent, timeout, kernel)
    return collect(notebook, exercises, stopped)


def _execute(notebook, directory: Path, timeout: int, kernel: str) -> str:
    """Run every cell of ``notebook`` in place; -> '' when all ran, else why execution stopped."""
    nbclient = _require("nbclient")
    from nbclient.exceptions import CellTimeoutError, DeadKernelError

    client = nbclient.NotebookClient(notebook, timeout=timeout, kernel_name=kernel, allow_errors=True,
                                     resources={"metadata": {"path": str(directory)}})
    started = False
    try:
        # The kernel's own log lines (e.g. ipykernel's warning about its TCP transport) are no grade: drop them.
        with client.setup_kernel(stderr=subprocess.DEVNULL):
            started = True
            for index, cell in enumerate(notebook.cells):
                client.execute_cell(cell, index, execution_count=client.code_cells_executed + 1)
    except CellTimeoutError:
        return f"a cell ran longer than the timeout of {timeout} s, so the notebook stopped there"
    except DeadKernelError:
        return "the kernel died (out of memory, or the code ended the process), so the notebook stopped there"
    except Exception as exc:
        if started:
            raise
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PoclabError(f"cannot start the Jupyter kernel {kernel!r} ({reason[:160]}); install one with "
                          f"{INSTALL}") from None
    return ""


def collect(notebook, exercises: list[tuple[str, int]], stopped: str = "") -> list[CheckResult]:
    """The results the executed ``notebook``'s check cells displayed, one per exercise; the last one of a name
    counts. An exercise without one fails with its check cell's error, or ``stopped``."""
    from poclab.grading.exercise import MIME_TYPE

    shown: dict[str, CheckResult] = {}
    for cell in notebook.cells:
        for output in cell.get("outputs", []) if cell.cell_type == "code" else []:
            data = output.get("data", {}) if output.get("output_type") in ("display_data", "execute_result") else {}
            record = data.get(MIME_TYPE)
            if isinstance(record, dict) and "name" in record:
                shown[record["name"]] = CheckResult(str(record["name"]), bool(record.get("passed")),
                                                    str(record.get("message", "")))
    results = []
    for name, index in exercises:
        if name in shown:
            results.append(shown[name])
            continue
        errors = [o for o in notebook.cells[index].get("outputs", []) if o.get("output_type") == "error"]
        if errors:
            message = (f"the check cell raised {errors[0].get('ename', 'an error')}: {errors[0].get('evalue', '')}"
                       "; does the cell defining your function run without an error?")
        elif stopped:
            message = f"not graded: {stopped}"
        else:
            message = "the check cell showed no result; keep its check(...) call as given"
        results.append(CheckResult(name, False, message))
    return results


def _require(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise PoclabError(f"grading notebooks needs {module} and a Jupyter kernel: {INSTALL}") from None
