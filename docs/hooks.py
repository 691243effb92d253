"""mkdocs hook: the repository's CHANGELOG.md is the site's changelog page, so it lives in one
place."""

from pathlib import Path

from mkdocs.structure.files import File

CHANGELOG = Path(__file__).resolve().parent.parent / "CHANGELOG.md"


def on_files(files, config):
    files.append(File.generated(config, "changelog.md", content=CHANGELOG.read_text()))
    return files
