"""The notebooks in a real browser: JupyterLab on 127.0.0.1, headless Chromium, every cell run, the 3D views checked.

Every notebook with 3D views, and what a user would see is checked on the page itself: each WebGL canvas shows a
shape (not only background pixels), no widget shows an error, moving a slider redraws its own output's views (for
every output that has sliders), orbiting a view moves the views linked to it, and the browser console shows no
errors. Needs Debian's Chromium (``apt-get install chromium``) and the ``playwright`` Python package; it fails,
never skips, when they are missing.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from browser_lab import (
    CHROMIUM, CHROMIUM_ARGS, changed_fraction, content_fraction, copy_without_outputs, drag, jupyter_lab,
)  # fmt: skip

pytestmark = pytest.mark.browser

NOTEBOOKS_DIR = Path(__file__).resolve().parents[1] / "notebooks"
# Every notebook with 3D views (03b, 05, 07 and the exercises have none), with the number of canvases its page shows.
CANVASES = {
    "00_quickstart.ipynb": 3,
    "01_sdf_and_tiling.ipynb": 4,
    "02_latent_space.ipynb": 7,
    "03_masking.ipynb": 4,
    "04_completion.ipynb": 3,
    "06_your_own_mesh.ipynb": 3,
    "08_refinement.ipynb": 2,
    "09_surface_rescue.ipynb": 3,
    "10_sampling.ipynb": 5,
}
# Groups of linked views, as (first canvas, number of canvases) in page order: orbiting the first view of a group
# must redraw every view of it (input + completion + ground truth; tile mask + partial shape; a path + the truth).
LINKED_GROUPS = {
    "00_quickstart.ipynb": ((0, 3),),
    "02_latent_space.ipynb": ((0, 3),),
    "03_masking.ipynb": ((0, 2), (2, 2)),
    "04_completion.ipynb": ((0, 3),),
    "06_your_own_mesh.ipynb": ((0, 3),),
    "08_refinement.ipynb": ((0, 2),),
    "09_surface_rescue.ipynb": ((0, 3),),
    "10_sampling.ipynb": ((0, 5),),
}
# Every output with an enabled slider gets one moved (its first enabled one unless named here, by the output's place
# among those outputs): the pictures of that output (its canvases and images) must change. An entry is (slider
# label, button to click first or None), or None to leave that output's sliders alone.
SLIDERS = {
    # 03's second output: the seed only changes the random tasks, so R50 is chosen first.
    "03_masking.ipynb": {0: ("kept layer", None), 1: ("seed (R tasks)", "R50")},
}
NOTEBOOKS = list(CANVASES)
# Checks that fail because of a known bug in a notebook or a viewer, with the bug: the test runs them anyway and ends
# as an expected failure (xfail) naming them when everything else passed; once one passes, the test fails and asks
# for its entry here to be removed (a strict xfail). Keys: (notebook, "canvas N" or "slider output K").
KNOWN_BROKEN: dict[tuple[str, str], str] = {}

# The notebook runs in the page with one thread: allow several times the run time it states ("Run time: about N s").
MIN_RUN_TIMEOUT_MS = 90_000
SLIDER_TIMEOUT_MS = 120_000
# A rendered shape covers far more than this share of its canvas; an empty or blank view covers none.
MIN_CONTENT = 0.01
MIN_CHANGE = 0.002
WIDGET_ERRORS = ("Error displaying widget", "Error rendering", "Failed to load model", "Could not create a view")


def run_timeout_ms(source: Path) -> int:
    """A generous limit for running every cell of ``source``: 60 s plus four times its stated run time."""
    match = re.search(r"Run time: about (\d+) s", source.read_text(encoding="utf-8")[:20_000])
    return max(MIN_RUN_TIMEOUT_MS, 60_000 + 4_000 * int(match.group(1))) if match else 10 * MIN_RUN_TIMEOUT_MS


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


# Outputs (in page order) that hold at least one enabled slider, and the enabled sliders in an output.
SLIDER_OUTPUTS = ".jp-Cell .jp-OutputArea:has(.widget-slider .noUi-target:not([disabled]))"
ENABLED_SLIDERS = ".widget-slider:has(.noUi-target:not([disabled]))"
# The pictures of an output: 3D canvases and image widgets (slices), not the static matplotlib figures of other cells.
PICTURES = "canvas, img.widget-image"


def find_slider(output, label: str | None):
    """The slider of ``output`` with this description label, or its first enabled slider."""
    sliders = output.locator(ENABLED_SLIDERS)
    if label is not None:
        sliders = sliders.filter(has=output.page.locator(".widget-label", has_text=label))
    assert sliders.count() >= 1, f"no enabled slider labelled {label!r} in the output" if label else "no slider"
    return sliders.first


def drag_slider(page, slider, dx: float, attempts: int = 3) -> tuple[str, str]:
    """Drag ``slider``'s handle by ``dx`` pixels, as a user would (the other way when it does not move: the handle
    may sit at that end); returns its readout (before, after).

    A drag on a page that is still laying out (JupyterLab renders cells lazily while it scrolls) can miss the
    handle, so it is tried up to ``attempts`` times each way, each time waiting up to a second for the readout.
    """
    handle, readout = slider.locator(".noUi-handle"), slider.locator(".widget-readout")
    before = after = readout.evaluate(READOUT_VALUE)
    for step in (dx, -dx):
        for _ in range(attempts):
            drag(page, handle, step, 0)
            for _ in range(10):
                after = readout.evaluate(READOUT_VALUE)
                if after != before:
                    return before, after
                page.wait_for_timeout(100)
    return before, after


def pictures(locator) -> list[bytes]:
    """PNG screenshots of the elements ``locator`` matches, in page order."""
    return [locator.nth(i).screenshot() for i in range(locator.count())]


def save(tmp_path: Path, name: str, before: list[bytes], after: list[bytes]) -> None:
    """Keep the screenshots in pytest's tmp_path, for a look when a check fails."""
    for i, (a, b) in enumerate(zip(before, after)):
        (tmp_path / f"{name}{i}_before.png").write_bytes(a)
        (tmp_path / f"{name}{i}_after.png").write_bytes(b)


@pytest.mark.parametrize("notebook", NOTEBOOKS)
def test_notebook_renders_and_reacts_in_chromium(notebook, tmp_path):
    source = NOTEBOOKS_DIR / notebook
    assert source.exists(), f"{source} is missing; the browser test needs it"
    assert CHROMIUM.exists(), f"{CHROMIUM} not found; install Debian's Chromium: apt-get install -y chromium"
    from playwright.sync_api import sync_playwright

    run_timeout = run_timeout_ms(source)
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
            page.on("pageerror", lambda error: console_errors.append(str(error)))
            page.goto(f"{url}/lab/tree/{notebook}?reset", wait_until="domcontentloaded")
            page.wait_for_function(
                "() => window.jupyterapp && window.jupyterapp.shell.currentWidget"
                " && window.jupyterapp.shell.currentWidget.sessionContext"
                " && window.jupyterapp.shell.currentWidget.sessionContext.session"
                " && window.jupyterapp.shell.currentWidget.sessionContext.session.kernel",
                timeout=MIN_RUN_TIMEOUT_MS,
            )
            assert page.evaluate(WEBGL_AVAILABLE), "Chromium offers no WebGL context"
            page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")
            page.wait_for_function(ALL_CELLS_DONE, timeout=run_timeout, polling=500)
            expected = CANVASES[notebook]
            page.wait_for_function(
                f"() => document.querySelectorAll('.jp-OutputArea canvas').length >= {expected}"
                " && !document.body.innerText.includes('Loading widget')",
                timeout=MIN_RUN_TIMEOUT_MS,
            )
            page.wait_for_timeout(1500)  # let three.js draw its first frames

            text = page.locator(".jp-Notebook").inner_text()
            for error in WIDGET_ERRORS:
                assert error not in text, f"a widget shows {error!r}"
            assert page.locator(".jp-OutputArea-output[data-mime-type='application/vnd.jupyter.stderr']").count() == 0
            assert page.locator(".jp-OutputArea-output[data-mime-type='application/vnd.jupyter.error']").count() == 0

            # Each canvas shows a shape, not only its background.
            canvases = page.locator(".jp-OutputArea canvas")
            assert canvases.count() == expected, f"{canvases.count()} canvases on the page; expected {expected}"
            known = []  # the KNOWN_BROKEN checks of this notebook, with whether each one failed

            def check(key: str, ok: bool, message: str) -> None:
                if (notebook, key) in KNOWN_BROKEN:
                    known.append((key, not ok))
                else:
                    assert ok, message

            drawn = pictures(canvases)
            save(tmp_path, "canvas", drawn, drawn)
            shown = [content_fraction(png) for png in drawn]
            for i, fraction in enumerate(shown):
                check(f"canvas {i}", fraction > MIN_CONTENT, f"canvas {i} shows only background: content {shown}")

            # Each output with sliders: moving one redraws that output's views.
            outputs = page.locator(SLIDER_OUTPUTS)
            choices = SLIDERS.get(notebook, {})
            for k in range(outputs.count()):
                choice = choices.get(k, (None, None))
                if choice is None:
                    continue
                label, click = choice
                output = outputs.nth(k)
                if click is not None:
                    button = output.locator(".widget-toggle-button", has_text=click)
                    drag(page, button, 0, 0)  # a click where nothing covers it
                    page.wait_for_function("el => el.classList.contains('mod-active')", arg=button.element_handle(),
                                           timeout=10_000)  # fmt: skip
                    page.wait_for_function(ALL_CELLS_DONE, timeout=SLIDER_TIMEOUT_MS, polling=300)
                    page.wait_for_timeout(1000)
                slider = find_slider(output, label)
                views = output.locator(PICTURES)
                assert views.count() >= 1, f"slider output {k} shows no canvas or image"
                before = pictures(views)
                value_before, value_after = drag_slider(page, slider, 100)
                assert value_after != value_before, f"output {k}: dragging the slider left its value at {value_before}"
                page.wait_for_function(ALL_CELLS_DONE, timeout=SLIDER_TIMEOUT_MS, polling=300)
                page.wait_for_timeout(1500)
                after = pictures(views)
                save(tmp_path, f"slider{k}_view", before, after)
                changes = [changed_fraction(a, b) for a, b in zip(before, after)]
                check(
                    f"slider output {k}", len(after) == len(before) and max(changes) > MIN_CHANGE,
                    f"output {k}: moving the slider from {value_before} to {value_after} changed no view: {changes}",
                )  # fmt: skip

            # Linked cameras: orbiting the first view of a group redraws every view of it from the new viewpoint.
            for start, size in LINKED_GROUPS.get(notebook, ()):
                group = [canvases.nth(i) for i in range(start, start + size)]
                before = [canvas.screenshot() for canvas in group]
                drag(page, group[0], 80, 20)
                page.wait_for_timeout(1500)
                after = [canvas.screenshot() for canvas in group]
                save(tmp_path, f"linked{start}_canvas", before, after)
                orbited = [changed_fraction(a, b) for a, b in zip(before, after)]
                assert min(orbited) > MIN_CHANGE, f"linked views {start}..{start + size - 1} did not follow: {orbited}"
            assert not console_errors, f"the browser console shows errors: {console_errors}"
            fixed = [key for key, failed in known if not failed]
            assert not fixed, f"{fixed} of {notebook} pass now: remove them from KNOWN_BROKEN"
            if known:
                pytest.xfail("; ".join(f"{key}: {KNOWN_BROKEN[notebook, key]}" for key, _ in known))
        finally:
            browser.close()
