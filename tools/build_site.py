"""Build a static HTML site of the executed notebooks, whose 3D views orbit in a browser with no network and no kernel.

Each notebook is executed (nbclient, keeping the widget state that ``tools/run_notebooks.py`` drops from the stored
notebooks) and converted by nbconvert's HTMLExporter with a small template (``tools/site/templates/poclab_site``)
that loads every script from the site's own ``assets/`` folder instead of a CDN:

- require.js, ``@jupyter-widgets/html-manager`` (the widget renderer and its icon fonts) and MathJax 2 come from the
  npm registry, pinned in ``tools/site/package.json`` / ``package-lock.json`` (``npm ci`` runs when they are missing);
- ``jupyter-threejs`` (pythreejs' front end) and three.js come from the installed pythreejs package's ``static/``.

Sliders that call back into Python do nothing on the site (there is no kernel); each page says so. ``index.html``
lists the pages with the stories from the notebook table in ``notebooks/README.md``.

    python tools/build_site.py                          # every notebooks/*.ipynb into build/site/
    python tools/build_site.py --exercises              # and the exercises and their solutions
    python tools/build_site.py notebooks/03_masking.ipynb --out /tmp/site
"""

from __future__ import annotations

import argparse
import html
import os
import re
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from notebook_env import NOTEBOOK_ENV  # the environment of the stored outputs, so the pages show their digits

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
SITE_TOOLS = ROOT / "tools" / "site"
NODE_MODULES = SITE_TOOLS / "node_modules"
TEMPLATE_DIR = SITE_TOOLS / "templates"
TEMPLATE = "poclab_site"
DEFAULT_OUT = ROOT / "build" / "site"
BANNER = "3D views orbit offline; sliders that run Python need `make lab`"
MATHJAX_CONFIG = "TeX-AMS_CHTML-full,Safe"
# What the pages use of each npm package (relative to its folder), copied to assets/<name>/.
NPM_ASSETS = {
    "requirejs": ("requirejs", ["require.js"]),
    "html-manager": ("@jupyter-widgets/html-manager/dist",
                     ["embed-amd.js", "libembed-amd.js", "*.woff2", "*.woff", "*.ttf", "*.eot", "*.svg"]),
    # MathJax 2 with the TeX input, the CommonHTML output and its TeX web fonts (the config TeX-AMS_CHTML-full).
    "mathjax": ("mathjax", ["MathJax.js", "LICENSE", *(f"config/{name}.js" for name in MATHJAX_CONFIG.split(",")),
                            "extensions", "jax/input/TeX", "jax/element", "jax/output/CommonHTML", "localization/en",
                            "fonts/HTML-CSS/TeX/woff"]),
}  # fmt: skip
PYTHREEJS_ASSETS = ["index.js", "three.js", "index.js.LICENSE.txt"]


def log(message: str) -> None:
    print(f"build_site: {message}", flush=True)


def ensure_node_modules() -> None:
    """``npm ci`` in tools/site unless the pinned packages are already installed there."""
    packages = ("requirejs", "@jupyter-widgets/html-manager", "mathjax")
    wanted = [NODE_MODULES / folder / "package.json" for folder in packages]
    installed, lock = NODE_MODULES / ".package-lock.json", SITE_TOOLS / "package-lock.json"
    if all(p.exists() for p in [*wanted, installed]) and installed.stat().st_mtime >= lock.stat().st_mtime:
        return
    npm = shutil.which("npm")
    if npm is None:
        raise SystemExit("build_site: npm not found; install Node.js (npm) to fetch the site's pinned scripts")
    log("npm ci in tools/site (the pinned require.js, html-manager and MathJax)")
    subprocess.run([npm, "ci", "--ignore-scripts", "--no-audit", "--no-fund"], cwd=SITE_TOOLS, check=True)


def copy_assets(out: Path) -> None:
    """Copy the scripts, fonts and pythreejs' front end into ``out/assets``."""
    import pythreejs

    assets = out / "assets"
    if assets.exists():
        shutil.rmtree(assets)
    sources = {name: (NODE_MODULES / folder, patterns) for name, (folder, patterns) in NPM_ASSETS.items()}
    sources["pythreejs"] = (Path(pythreejs.__file__).parent / "static", PYTHREEJS_ASSETS)
    for name, (source, patterns) in sources.items():
        for pattern in patterns:
            matches = sorted(source.glob(pattern))
            if not matches:
                raise SystemExit(f"build_site: {source / pattern} is missing")
            for match in matches:
                target = assets / name / match.relative_to(source)
                target.parent.mkdir(parents=True, exist_ok=True)
                if match.is_dir():
                    shutil.copytree(match, target)
                else:
                    shutil.copy2(match, target)


def page_path(notebook: Path, out: Path) -> Path:
    """Where a notebook's page goes: notebooks/X.ipynb -> out/X.html, notebooks/sub/X.ipynb -> out/sub/X.html."""
    try:
        relative = notebook.resolve().relative_to(NOTEBOOKS)
    except ValueError:
        relative = Path(notebook.name)
    return out / relative.with_suffix(".html")


def build_page(notebook: Path, page: Path, out: Path, timeout: int) -> tuple[float, float]:
    """Execute ``notebook`` keeping its widget state and write its offline page; returns (seconds, MB)."""
    os.environ.update(NOTEBOOK_ENV)
    import nbformat
    from nbclient import NotebookClient
    from nbconvert import HTMLExporter

    nb = nbformat.read(notebook, as_version=4)
    started = time.perf_counter()
    NotebookClient(
        nb, timeout=timeout, kernel_name="python3", store_widget_state=True,
        resources={"metadata": {"path": str(notebook.parent)}},
    ).execute()  # fmt: skip
    elapsed = time.perf_counter() - started
    prefix = os.path.relpath(out, page.parent).replace(os.sep, "/")
    prefix = "" if prefix == "." else prefix + "/"
    assets = prefix + "assets/"
    exporter = HTMLExporter(
        template_name=TEMPLATE, extra_template_basedirs=[str(TEMPLATE_DIR)],
        require_js_url=assets + "requirejs/require.js",
        widget_renderer_url=assets + "html-manager/embed-amd.js",
        mathjax_url=assets + f"mathjax/MathJax.js?config={MATHJAX_CONFIG}",
    )  # fmt: skip
    resources = {"metadata": {"name": notebook.stem}, "poclab_assets": assets, "poclab_index": prefix + "index.html"}
    body, _ = exporter.from_notebook_node(nb, resources=resources)
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(body, encoding="utf-8")
    return elapsed, page.stat().st_size / 1e6


def notebook_table() -> list[tuple[str, str]]:
    """(file name, story) for each row of the table in notebooks/README.md, in its order."""
    rows = []
    for line in (NOTEBOOKS / "README.md").read_text(encoding="utf-8").splitlines():
        match = re.match(r"\|\s*`([^`]+\.ipynb)`\s*\|\s*(.*?)\s*\|", line)
        if match:
            rows.append((match.group(1), match.group(2)))
    return rows


def inline_markdown(text: str) -> str:
    """The table's few markdown spans (`code`) as HTML, everything else escaped."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(text))


def write_index(out: Path, pages: dict[Path, Path]) -> None:
    """``out/index.html``: the notebook table's pages with their stories, then any other pages built."""
    built = {notebook.resolve(): page for notebook, page in pages.items()}
    rows, listed = [], set()
    for name, story in notebook_table():
        notebook = (NOTEBOOKS / name).resolve()
        if notebook in built:
            link = built[notebook].relative_to(out).as_posix()
            title = html.escape(Path(name).stem)
            rows.append(f"<tr><td><a href='{link}'>{title}</a></td><td>{inline_markdown(story)}</td></tr>")
            listed.add(notebook)
    others = []
    for notebook, page in sorted(built.items(), key=lambda item: str(item[1])):
        if notebook not in listed:
            relative = page.relative_to(out)
            name = html.escape(relative.with_suffix("").as_posix())
            others.append(f"<li><a href='{relative.as_posix()}'>{name}</a></li>")
    table = "<table><tr><th>notebook</th><th>story</th></tr>\n" + "\n".join(rows) + "\n</table>" if rows else ""
    extra = "<h2>More pages</h2>\n<ul>\n" + "\n".join(others) + "\n</ul>" if others else ""
    out.joinpath("index.html").write_text(
        f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>poclab notebooks</title>
<style>
body {{ font-family: sans-serif; max-width: 60em; margin: 2em auto; line-height: 1.4; }}
table {{ border-collapse: collapse; }}
td, th {{ border: 1px solid #ccc; padding: 4px 8px; text-align: left; vertical-align: top; }}
.note {{ background: #fff4d6; border: 1px solid #e0c070; padding: 8px 12px; }}
</style>
</head>
<body>
<h1>poclab: the notebooks, executed</h1>
<p class="note">{html.escape(BANNER).replace("`make lab`", "<code>make lab</code>")}. These pages need no network
and no Python: drag a 3D view to orbit it, scroll to zoom. Everything that computes (sliders, buttons, uploads) needs
a running kernel: <code>make lab</code> in a clone of the repository.</p>
{table}
{extra}
</body>
</html>
""",
        encoding="utf-8",
    )


def expected_seconds(notebook: Path) -> float:
    """The run time a notebook states in its opening ("Run time: about N s"), to start the long ones first."""
    match = re.search(r"Run time: about (\d+) s", notebook.read_text(encoding="utf-8")[:20_000])
    return float(match.group(1)) if match else 0.0


def build_site(notebooks: list[Path], out: Path, jobs: int = 2, timeout: int = 900) -> dict[Path, Path]:
    """Build the pages of ``notebooks``, the assets and the index into ``out``; returns {notebook: page}."""
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    ensure_node_modules()
    copy_assets(out)
    pages = {notebook.resolve(): page_path(notebook, out) for notebook in notebooks}
    order = sorted(pages, key=expected_seconds, reverse=True)
    failures = []
    started = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(order)))) as pool:
        futures = {pool.submit(build_page, notebook, pages[notebook], out, timeout): notebook for notebook in order}
        for future in as_completed(futures):
            notebook = futures[future]
            try:
                seconds, size = future.result()
            except Exception as error:  # a failing cell: report it, build the rest
                failures.append(notebook)
                log(f"{notebook.name}: FAILED: {type(error).__name__}: {str(error)[-2000:]}")
                continue
            log(f"{pages[notebook].relative_to(out)}: executed in {seconds:.1f} s, {size:.1f} MB")
    write_index(out, {n: p for n, p in pages.items() if n not in failures})
    total = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
    seconds = time.perf_counter() - started
    log(f"{len(pages) - len(failures)} of {len(pages)} pages in {out} ({total:.0f} MB) after {seconds:.0f} s")
    if failures:
        raise SystemExit(f"build_site: {len(failures)} notebook(s) failed: {', '.join(n.name for n in failures)}")
    return pages


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("notebooks", nargs="*", type=Path, help="default: every notebooks/*.ipynb")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the site folder (default: build/site)")
    parser.add_argument("--exercises", action="store_true", help="also notebooks/exercises and notebooks/solutions")
    parser.add_argument("--jobs", type=int, default=2, help="notebooks executed at once, a process each (default 2)")
    parser.add_argument("--timeout", type=int, default=900, help="seconds a cell may run (default 900)")
    args = parser.parse_args(argv)
    notebooks = args.notebooks or sorted(NOTEBOOKS.glob("*.ipynb"))
    if args.exercises:
        notebooks += sorted(NOTEBOOKS.glob("exercises/*.ipynb")) + sorted(NOTEBOOKS.glob("solutions/*.ipynb"))
    missing = [str(n) for n in notebooks if not n.exists()]
    if missing:
        parser.error(f"no such notebook: {', '.join(missing)}")
    build_site(notebooks, args.out, jobs=args.jobs, timeout=args.timeout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
