"""The notebooks in a real browser: JupyterLab on 127.0.0.1, headless Chromium, every cell run, the 3D views checked.

What a user would see is checked on the page itself: a WebGL canvas with a shape in it (not only background
pixels), sliders, no widget showing an error, and a moved slider changing the picture. Needs Debian's Chromium
(``apt-get install chromium``) and the ``playwright`` Python package; it fails, never skips, when they are missing.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from browser_lab import CHROMIUM, CHROMIUM_ARGS, changed_fraction, content_fraction, copy_without_outputs, jupyter_lab

pytestmark = pytest.mark.browser

NOTEBOOKS_DIR = Path(__file__).resolve().parents[1] / "notebooks"
REQUIRED = "03_masking.ipynb"
# Notebooks with 3D widgets and sliders, and the label of the slider to move (None: the first one that is enabled).
CANDIDATES = {REQUIRED: "kept layer", "04_completion.ipynb": None}
# The notebook's canvases in page order, cut into groups of linked views of these sizes (tile mask + partial shape,
# twice in 03: the strategies and the evaluation tasks; input + completion + ground truth in 04): orbiting the first
# view of a group must redraw every view of that group.
LINKED_GROUPS = {REQUIRED: (2, 2), "04_completion.ipynb": (3,)}
NOTEBOOKS = [name for name in CANDIDATES if name == REQUIRED or (NOTEBOOKS_DIR / name).exists()]

RUN_TIMEOUT_MS = 60_000
# A rendered shape covers far more than this share of its canvas; an empty or blank view covers none.
MIN_CONTENT = 0.01
MIN_CHANGE = 0.002
WIDGET_ERRORS = ("Error displaying widget", "Error rendering", "Failed to load model", "Could not create a view")

# Run in the page: every cell done (no "[*]" prompt, every code cell numbered) and the kernel idle.
ALL_CELLS_DONE = """() => {
  const panel = window.jupyterapp.shell.currentWidget;
  if (!panel || !panel.sessionContext || !panel.sessionContext.session) return false;
  const kernel = panel.sessionContext.session.kernel;
  if (!kernel || kernel.status !== 'idle') return false;
  const prompts = [...document.querySelectorAll('.jp-CodeCell .jp-InputPrompt')].map(p => p.textContent.trim());
  return prompts.length > 0 && prompts.every(p => /^\\[\\d+\\]:$/.test(p));
}"""
READOUT_VALUE = "el => el.value !== undefined ? el.value : el.textContent"  # an <input> in some ipywidgets versions
WEBGL_AVAILABLE = "() => !!document.createElement('canvas').getContext('webgl')"


def find_slider(page, label: str | None):
    """The slider widget with this description label, or the first enabled slider."""
    sliders = page.locator(".jp-OutputArea .widget-slider")
    if label is not None:
        sliders = sliders.filter(has=page.locator(".widget-label", has_text=label))
    else:
        sliders = sliders.filter(has_not=page.locator(".noUi-target[disabled]"))
    assert sliders.count() >= 1, f"no enabled slider labelled {label!r} on the page" if label else "no enabled slider"
    return sliders.first


# Run in the page on an element: is it (or something inside it) what a click at the middle of its box would hit?
UNDER_POINTER = """el => {
  const box = el.getBoundingClientRect();
  const hit = document.elementFromPoint(box.x + box.width / 2, box.y + box.height / 2);
  return hit !== null && (el === hit || el.contains(hit));
}"""


def drag(page, locator, dx: float, dy: float) -> None:
    """Press the mouse in the middle of ``locator``'s element and move it by (dx, dy) pixels.

    The element is scrolled to the middle of the view first (at an edge, the notebook's toolbar can cover it), and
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


def drag_slider(page, slider, dx: float, attempts: int = 3) -> tuple[str, str]:
    """Drag ``slider``'s handle by ``dx`` pixels, as a user would; returns its readout (before, after).

    A drag on a page that is still laying out (JupyterLab renders cells lazily while it scrolls) can miss the
    handle, so it is tried up to ``attempts`` times, each time waiting up to a second for the readout to change.
    """
    handle, readout = slider.locator(".noUi-handle"), slider.locator(".widget-readout")
    before = readout.evaluate(READOUT_VALUE)
    for _ in range(attempts):
        drag(page, handle, dx, 0)
        for _ in range(10):
            after = readout.evaluate(READOUT_VALUE)
            if after != before:
                return before, after
            page.wait_for_timeout(100)
    return before, after


def canvas_pictures(page, which: slice = slice(None)) -> list[bytes]:
    """PNG screenshots of the canvases in the notebook's outputs (``which`` of them, in page order; default all)."""
    canvases = page.locator(".jp-OutputArea canvas")
    return [canvases.nth(i).screenshot() for i in range(canvases.count())[which]]


@pytest.mark.parametrize("notebook", NOTEBOOKS)
def test_notebook_renders_and_reacts_in_chromium(notebook, tmp_path):
    source = NOTEBOOKS_DIR / notebook
    assert source.exists(), f"{source} is missing; the browser test needs it"
    assert CHROMIUM.exists(), f"{CHROMIUM} not found; install Debian's Chromium: apt-get install -y chromium"
    from playwright.sync_api import sync_playwright

    root = tmp_path / "lab"
    root.mkdir()
    copy_without_outputs(source, root)
    with jupyter_lab(root) as url, sync_playwright() as playwright:
        browser = playwright.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1400, "height": 1000},
        )  # fmt: skip
        try:
            page = browser.pages[0] if browser.pages else browser.new_page()
            console_errors = []
            page.on("console", lambda message: message.type == "error" and console_errors.append(message.text))
            page.goto(f"{url}/lab/tree/{notebook}?reset", wait_until="domcontentloaded")
            page.wait_for_function(
                "() => window.jupyterapp && window.jupyterapp.shell.currentWidget"
                " && window.jupyterapp.shell.currentWidget.sessionContext"
                " && window.jupyterapp.shell.currentWidget.sessionContext.session"
                " && window.jupyterapp.shell.currentWidget.sessionContext.session.kernel",
                timeout=RUN_TIMEOUT_MS,
            )
            assert page.evaluate(WEBGL_AVAILABLE), "Chromium offers no WebGL context"
            page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")
            page.wait_for_function(ALL_CELLS_DONE, timeout=RUN_TIMEOUT_MS, polling=500)
            page.wait_for_function(
                "() => document.querySelectorAll('.jp-OutputArea canvas').length > 0"
                " && !document.body.innerText.includes('Loading widget')",
                timeout=RUN_TIMEOUT_MS,
            )
            page.wait_for_timeout(1500)  # let three.js draw its first frames

            text = page.locator(".jp-Notebook").inner_text()
            for error in WIDGET_ERRORS:
                assert error not in text, f"a widget shows {error!r}"
            assert page.locator(".jp-OutputArea-output[data-mime-type='application/vnd.jupyter.stderr']").count() == 0
            assert page.locator(".jp-OutputArea-output[data-mime-type='application/vnd.jupyter.error']").count() == 0
            assert page.locator(".jp-OutputArea .widget-slider").count() >= 1, "no sliders on the page"

            slider = find_slider(page, CANDIDATES[notebook])
            before = canvas_pictures(page)
            shown = [content_fraction(png) for png in before]
            assert max(shown) > MIN_CONTENT, f"every canvas shows only background: content fractions {shown}"

            value_before, value_after = drag_slider(page, slider, 100)  # scrolls back: the screenshots scrolled away
            assert value_after != value_before, f"dragging the slider handle left its value at {value_before}"
            page.wait_for_function(ALL_CELLS_DONE, timeout=RUN_TIMEOUT_MS, polling=300)
            page.wait_for_timeout(1500)
            after = canvas_pictures(page)
            for i, (a, b) in enumerate(zip(before, after)):  # kept in pytest's tmp_path for a look when it fails
                (tmp_path / f"canvas{i}_before.png").write_bytes(a)
                (tmp_path / f"canvas{i}_after.png").write_bytes(b)
            changes = [changed_fraction(a, b) for a, b in zip(before, after)]
            assert len(after) == len(before) and max(changes) > MIN_CHANGE, f"no canvas changed: {changes}"

            # Linked cameras: orbiting the first view of a group redraws every view of it from the new viewpoint.
            sizes = LINKED_GROUPS[notebook]
            expected = sum(sizes)
            assert len(after) == expected, f"{len(after)} canvases on the page; the groups {sizes} expect {expected}"
            start = 0
            for size in sizes:
                group = slice(start, start + size)
                before = canvas_pictures(page, group)
                drag(page, page.locator(".jp-OutputArea canvas").nth(start), 80, 20)
                page.wait_for_timeout(1500)
                orbited = [changed_fraction(a, b) for a, b in zip(before, canvas_pictures(page, group))]
                assert min(orbited) > MIN_CHANGE, f"linked views {group} did not all follow: {orbited}"
                start += size
            assert not console_errors, f"the browser console shows errors: {console_errors}"
        finally:
            browser.close()
