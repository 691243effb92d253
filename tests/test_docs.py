"""The README and the docs site: small, current, buildable, and free of history."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fleetmap.experiments.reference import DOCS, PAGES, undocumented_fields

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES_FOR_USERS = [README, *sorted((ROOT / "docs").rglob("*.md"))]
# History belongs in CHANGELOG.md and commit bodies: no commit hashes, machine names or dates.
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
MACHINE = re.compile(r"\bmachines? [A-Z]\b")
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")


def test_readme_is_one_page_with_its_two_pictures():
    text = README.read_text()
    assert len(text.encode()) <= 10_240
    for picture in ("docs/images/merged_map.png", "docs/images/coverage.png"):
        assert f"]({picture})" in text and (ROOT / picture).is_file()


@pytest.mark.parametrize("page", PAGES_FOR_USERS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_history_in_the_readme_or_the_docs(page):
    text = page.read_text()
    for pattern in (HASH, MACHINE, DATE):
        found = pattern.findall(text)
        assert not found, f"{page.relative_to(ROOT)}: {found[:5]}"


def test_the_generated_references_match_the_code():
    for name, make in PAGES.items():
        assert (DOCS / name).read_text() == make(), (
            f"docs/reference/{name} is stale: python -m fleetmap.experiments.reference"
        )
    assert undocumented_fields() == []


@pytest.mark.skipif(
    shutil.which("mkdocs") is None
    and subprocess.run([sys.executable, "-c", "import mkdocs"]).returncode != 0,
    reason="mkdocs is not installed: pip install '.[docs]'",
)
def test_the_docs_site_builds_strict(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"},
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "site" / "reference" / "config" / "index.html").is_file()
    assert (tmp_path / "site" / "changelog" / "index.html").is_file()
