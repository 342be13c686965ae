"""Re-execute the notebooks in place and store them without the saved widget state.

Notebooks are committed with their outputs (static figures show in a repository preview) and checked by strict
nbval, so they are re-executed whenever the library or the shipped weights change. The saved widget state
(``metadata.widgets``: every pythreejs buffer of every viewer) is dropped: it is regenerated whenever a notebook
runs, nbval does not read it, and it would make up most of each file.

    python tools/run_notebooks.py                       # every notebook in notebooks/
    python tools/run_notebooks.py notebooks/04_completion.ipynb
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

from notebook_env import NOTEBOOK_ENV  # this file's folder is on sys.path when it runs as a script

ROOT = Path(__file__).resolve().parents[1]
# nbval checks the stored outputs in NOTEBOOK_ENV (one thread, fixed x86 kernels): execute the same way so that they
# match.
os.environ.update(NOTEBOOK_ENV)


def run_notebook(path: Path, timeout: int = 600) -> float:
    """Execute ``path`` in its own directory, strip the widget state, write it back atomically; returns seconds."""
    nb = nbformat.read(path, as_version=4)
    started = time.perf_counter()
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    elapsed = time.perf_counter() - started
    nb.metadata.pop("widgets", None)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        nbformat.write(nb, f)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("notebooks", nargs="*", type=Path, help="default: every notebooks/*.ipynb")
    args = parser.parse_args(argv)
    paths = args.notebooks or sorted((ROOT / "notebooks").glob("*.ipynb"))
    for path in paths:
        seconds = run_notebook(path.resolve())
        size = path.stat().st_size / 1e6
        print(f"{path}: executed in {seconds:.1f} s, {size:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
