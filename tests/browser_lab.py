"""Helpers for the real-browser test: a throw-away JupyterLab server and a headless Chromium driven by Playwright.

The server listens on 127.0.0.1 only, with no token, in a temporary root directory that holds a copy of the notebook
under test (outputs stripped, so every widget on the page comes from this run). Jupyter's config, data, runtime and
workspace directories point into the same temporary tree, so a user's settings cannot change what the test sees.
Chromium is Debian's package (``/usr/bin/chromium``), started with a fresh profile and the flags a container needs.
"""

from __future__ import annotations

import contextlib
import io
import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import nbformat
import numpy as np
from PIL import Image

CHROMIUM = Path("/usr/bin/chromium")
# Flags for Chromium in a container without a GPU or a network; --headless comes from Playwright.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def copy_without_outputs(notebook: Path, directory: Path) -> Path:
    """Write ``notebook`` into ``directory`` with outputs, execution counts and saved widget state removed."""
    nb = nbformat.read(notebook, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    nb.metadata.pop("widgets", None)
    target = directory / notebook.name
    nbformat.write(nb, target)
    return target


@contextlib.contextmanager
def jupyter_lab(root: Path, timeout_s: float = 60.0) -> Iterator[str]:
    """Run JupyterLab on a free port of 127.0.0.1 serving ``root``; yields its base URL, stops it afterwards."""
    port = free_port()
    home = root / ".jupyter-home"
    home.mkdir()
    env = {
        **os.environ,
        "JUPYTER_CONFIG_DIR": str(home / "config"),
        "JUPYTER_DATA_DIR": str(home / "data"),
        "JUPYTER_RUNTIME_DIR": str(home / "runtime"),
        "JUPYTERLAB_WORKSPACES_DIR": str(home / "workspaces"),
        "IPYTHONDIR": str(home / "ipython"),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
    }
    command = [
        sys.executable, "-m", "jupyterlab", "--no-browser", "--allow-root", "--ip=127.0.0.1", f"--port={port}",
        f"--ServerApp.root_dir={root}", "--IdentityProvider.token=", "--ServerApp.password=",
        "--LabApp.expose_app_in_browser=True", "--LabApp.news_url=None",
        "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
    ]  # fmt: skip
    log = open(home / "server.log", "wb")
    server = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=root)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if server.poll() is not None:
                raise RuntimeError(f"JupyterLab exited with {server.returncode}:\n{(home / 'server.log').read_text()}")
            try:
                urllib.request.urlopen(f"{url}/api/status", timeout=2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"JupyterLab did not answer within {timeout_s:.0f} s") from None
                time.sleep(0.3)
        yield url
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        log.close()


def content_fraction(png: bytes) -> float:
    """Fraction of pixels of a screenshot that differ clearly from its background (the top-left pixel's colour)."""
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    background = rgb[0, 0]
    return float((np.abs(rgb - background).max(axis=2) > 24).mean())


def changed_fraction(before: bytes, after: bytes) -> float:
    """Fraction of pixels that differ clearly between two screenshots of one element (1.0 if the sizes differ)."""
    a = np.asarray(Image.open(io.BytesIO(before)).convert("RGB"), dtype=np.int16)
    b = np.asarray(Image.open(io.BytesIO(after)).convert("RGB"), dtype=np.int16)
    if a.shape != b.shape:
        return 1.0
    return float((np.abs(a - b).max(axis=2) > 24).mean())


# Run in the page on an element: is it (or something inside it) what a click at the middle of its box would hit?
UNDER_POINTER = """el => {
  const box = el.getBoundingClientRect();
  const hit = document.elementFromPoint(box.x + box.width / 2, box.y + box.height / 2);
  return hit !== null && (el === hit || el.contains(hit));
}"""


def drag(page, locator, dx: float, dy: float) -> None:
    """Press the mouse in the middle of ``locator``'s element and move it by (dx, dy) pixels.

    The element is scrolled to the middle of the view first (at an edge, a toolbar or a banner can cover it), and
    the press waits until the element is what lies under the pointer, not whatever was scrolled past.
    """
    locator.evaluate("el => el.scrollIntoView({block: 'center', inline: 'center'})")
    for _ in range(20):
        page.wait_for_timeout(100)
        if locator.evaluate(UNDER_POINTER):
            break
    else:
        raise AssertionError("another element covers the middle of the one to drag, two seconds after scrolling to it")
    box = locator.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + dx, y + dy, steps=8)
    page.mouse.up()
