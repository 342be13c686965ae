"""The offline site (``make site``, tools/build_site.py) in a real browser with the network cut off.

Two small widget notebooks are built with the site's own builder into a temporary folder, and each page is opened
from ``file://`` in headless Chromium with every request that is not a local file aborted: each 3D view must be
drawn, a drag on a view must orbit it (and the views linked to it), the banner must say what needs ``make lab``,
no request may have needed the network and the console shows no errors. Needs Debian's Chromium, the ``playwright``
package and npm (the builder runs ``npm ci`` in tools/site the first time); it fails, never skips, without them.
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import pytest

from browser_lab import CHROMIUM, CHROMIUM_ARGS, changed_fraction, content_fraction, drag

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
# Small notebooks with 3D views, and the groups of linked views on their page, in order (00: input, completion and
# ground truth; 03: tile mask + partial shape, for the strategies and for the tasks).
PAGES = {"00_quickstart": (3,), "03_masking": (2, 2)}
MIN_CONTENT = 0.01
MIN_CHANGE = 0.002
LOAD_TIMEOUT_MS = 60_000
WIDGET_ERRORS = ("Error displaying widget", "Error rendering", "Failed to load model", "Could not create a view")


def load_builder():
    """tools/build_site.py as a module; importable by name, so that its worker processes find it too."""
    tools = str(ROOT / "tools")
    if tools not in sys.path:
        sys.path.insert(0, tools)
    return importlib.import_module("build_site")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    builder = load_builder()
    builder.build_site([ROOT / "notebooks" / f"{name}.ipynb" for name in PAGES], out, jobs=2)
    return out


def test_the_site_has_an_index_assets_and_no_remote_scripts(site):
    index = (site / "index.html").read_text(encoding="utf-8")
    for name in PAGES:
        assert f"href='{name}.html'" in index, f"index.html does not link {name}.html"
    for asset in ("requirejs/require.js", "html-manager/embed-amd.js", "pythreejs/index.js", "pythreejs/three.js",
                  "mathjax/MathJax.js", "mathjax/config/TeX-AMS_CHTML-full.js"):  # fmt: skip
        assert (site / "assets" / asset).is_file(), f"assets/{asset} is missing"
    for name in PAGES:
        page = (site / f"{name}.html").read_text(encoding="utf-8")
        assert "application/vnd.jupyter.widget-state+json" in page, f"{name}.html has no widget state"
        assert "sliders that run Python need" in page and "make lab" in page
        remote = re.findall(r"""(?:src|href)=["'](https?://[^"']+)""", page)
        remote += re.findall(r"""(?:widgetRendererSrc|mathjax_url)\s*=\s*['"](https?://[^'"]+)""", page)
        assert not remote, f"{name}.html loads from the network: {remote}"


@pytest.mark.parametrize("name", PAGES)
def test_a_page_draws_and_orbits_its_3d_views_offline(site, name, tmp_path):
    assert CHROMIUM.exists(), f"{CHROMIUM} not found; install Debian's Chromium: apt-get install -y chromium"
    from playwright.sync_api import sync_playwright

    blocked, failed, console_errors = [], [], []

    def local_files_only(route):
        if route.request.url.startswith("file://"):
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort()

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.route("**/*", local_files_only)
            page.on("console", lambda message: message.type == "error" and console_errors.append(message.text))
            page.on("pageerror", lambda error: console_errors.append(str(error)))
            page.on("requestfailed", lambda request: failed.append(request.url))
            page.goto((site / f"{name}.html").as_uri(), wait_until="load")
            sizes = PAGES[name]
            expected = sum(sizes)
            page.wait_for_function(
                f"() => document.querySelectorAll('canvas').length >= {expected}", timeout=LOAD_TIMEOUT_MS
            )
            page.wait_for_timeout(1500)  # let three.js draw its first frames
            text = page.locator("body").inner_text()
            for error in WIDGET_ERRORS:
                assert error not in text, f"a widget shows {error!r}"
            assert "3D views orbit offline; sliders that run Python need make lab" in " ".join(text.split())

            canvases = page.locator("canvas")
            assert canvases.count() == expected, f"{canvases.count()} canvases; expected {expected}"
            pictures = [canvases.nth(i).screenshot() for i in range(expected)]
            shown = [content_fraction(png) for png in pictures]
            assert min(shown) > MIN_CONTENT, f"a 3D view shows only background: content fractions {shown}"

            start = 0
            for size in sizes:  # a drag on the first view of a group orbits every view of that group
                before = [canvases.nth(i).screenshot() for i in range(start, start + size)]
                drag(page, canvases.nth(start), 80, 20)
                page.wait_for_timeout(1000)
                after = [canvases.nth(i).screenshot() for i in range(start, start + size)]
                for i, (a, b) in enumerate(zip(before, after)):  # kept in pytest's tmp_path for a look when it fails
                    (tmp_path / f"canvas{start + i}_before.png").write_bytes(a)
                    (tmp_path / f"canvas{start + i}_after.png").write_bytes(b)
                orbited = [changed_fraction(a, b) for a, b in zip(before, after)]
                assert min(orbited) > MIN_CHANGE, f"views {start}..{start + size - 1} did not all orbit: {orbited}"
                start += size

            assert not blocked, f"the page asked the network for {blocked}"
            assert not failed, f"requests failed: {failed}"
            assert not console_errors, f"the browser console shows errors: {console_errors}"
        finally:
            browser.close()
