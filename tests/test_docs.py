"""The documentation matches the code: the CLI reference is generated and current, links resolve, no stray sources."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGES = ["cli", "training", "data", "performance", "metrics", "differences", "conventions"]


def test_the_cli_reference_is_what_the_parsers_say():
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "cli_docs.py"), "--check"], capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr


def test_every_core_command_documents_every_flag():
    text = (ROOT / "docs" / "cli.md").read_text()
    for flag in ("--set", "--retrieval-data", "--keep-given", "--runtime", "--sdf-loss-weight", "--slt-ad", "--bar"):
        assert f"`{flag}`" in text, flag
    for gone in ("--rescue", "--hint-data", "--retrieval-hint", "--channels-last", "--no-hint"):
        assert f"`{gone}`" not in text, gone


def test_the_docs_pages_exist_and_their_relative_links_resolve():
    pages = [ROOT / "README.md", ROOT / "poclab" / "weights" / "MODEL_CARD.md",
             *(ROOT / "docs" / f"{name}.md" for name in PAGES)]
    for page in pages:
        assert page.is_file(), page
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)} links to a missing {target}"


def test_the_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 110
    assert "POC-SLT: Partial Object Completion with SDF Latent" in " ".join(text.split())
    for name in PAGES:
        assert f"docs/{name}.md" in text, name


def test_no_source_cites_a_file_the_repository_does_not_hold():
    files = [p for p in ROOT.glob("poclab/**/*.py")] + list(ROOT.glob("docs/*.md")) + [ROOT / "README.md"]
    cited = [str(p.relative_to(ROOT)) for p in files if re.search(r"\bSPEC\b", p.read_text())]
    assert cited == []


def test_the_notebook_environment_is_written_as_it_is_defined():
    """tools/notebook_env.py defines the environment; the pages that show the nbval command spell it the same."""
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        from notebook_env import shell_assignments
    finally:
        sys.path.remove(str(ROOT / "tools"))
    words = shell_assignments()
    assert words.startswith("OMP_NUM_THREADS=1 ")
    for page in (ROOT / "notebooks" / "README.md", ROOT / "docs" / "exercises.md"):
        assert words in page.read_text(), f"{page.relative_to(ROOT)} runs nbval in another environment than {words}"
    make = subprocess.run(["make", "-n", "test"], cwd=ROOT, capture_output=True, text=True)  # prints, runs nothing
    assert make.returncode == 0, make.stderr
    assert f"{words} .venv/bin/python -m pytest --nbval notebooks" in make.stdout
