"""The docs' generated references: every configuration key (from the config dataclasses and
the comments on their fields) and every metrics.json key (from experiments.metrics_schema).

    python -m fleetmap.experiments.reference [--check]

writes docs/reference/config.md and docs/reference/metrics.md; --check exits 1 if the committed
pages differ from what the code gives (the tests run that check).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import re
import sys
import tokenize
from pathlib import Path

from fleetmap.experiments.config import TABLES, RunConfig
from fleetmap.experiments.metrics_schema import METRICS_SCHEMA

DOCS = Path(__file__).resolve().parents[1] / "docs" / "reference"

# Field-name suffixes and the unit they carry.
UNITS = (
    ("_mps", "m/s"),
    ("_radps", "rad/s"),
    ("_rad", "rad"),
    ("_deg", "deg"),
    ("_m2", "m²"),
    ("_m", "m"),
    ("_s", "s"),
    ("_hz", "Hz"),
    ("_bytes_per_s", "B/s"),
    ("_bytes", "B"),
    ("_kbps", "kB/s"),
    ("_cells", "cells"),
)


def unit_of(name: str) -> str:
    for suffix, unit in sorted(UNITS, key=lambda u: -len(u[0])):  # longest suffix first
        if name.endswith(suffix):
            return unit
    return ""


def field_comments(cls: type) -> dict[str, str]:
    """{field: its comment}: the comment lines right above a field and the one after it on its
    line, joined into one line."""
    source = inspect.getsource(cls)
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    lines = source.splitlines()
    found = {}
    for f in dataclasses.fields(cls):
        pattern = re.compile(rf"^\s+{f.name}\s*:")
        row = next((k for k, line in enumerate(lines, 1) if pattern.match(line)), None)
        if row is None:
            continue
        above, k = [], row - 1
        while k in comments and lines[k - 1].strip().startswith("#"):
            above.insert(0, comments[k])
            k -= 1
        parts = above + ([comments[row]] if row in comments else [])
        found[f.name] = " ".join(parts)
    for names, text in _docstring_fields(cls).items():
        for name in names:
            found[name] = found.get(name) or text
    return found


def _docstring_fields(cls: type) -> dict[tuple[str, ...], str]:
    """Fields a class docstring describes as "name: text" or "a, b: text" paragraphs, with
    their indented continuation lines."""
    out: dict[tuple[str, ...], list[str]] = {}
    names: tuple[str, ...] | None = None
    fields = {f.name for f in dataclasses.fields(cls)}
    for line in (inspect.getdoc(cls) or "").splitlines() if _summary(cls) else []:
        head = re.match(r"^([a-z_][a-z0-9_, ]*):\s(.*)$", line)
        if head and set(n.strip() for n in head.group(1).split(",")) <= fields:
            names = tuple(n.strip() for n in head.group(1).split(","))
            out[names] = [head.group(2)]
        elif names and line.startswith("    "):
            out[names].append(line.strip())
        else:
            names = None
    return {k: " ".join(v) for k, v in out.items()}


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(map(repr, value)).replace("'", '"') + "]"
    return repr(value)


def _type(f: dataclasses.Field) -> str:
    text = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    return text.replace("|", "\\|")


def config_reference() -> str:
    """The configuration reference page, Markdown."""
    out = [
        "# Configuration reference",
        "",
        "Every key of a run configuration TOML, by table: its type, default, unit and "
        "meaning. Unknown keys are errors naming the key. `fleetmap run` writes the "
        "resolved configuration of every run to `OUT/config.toml`.",
        "",
        "This page is generated from the configuration classes "
        "(`python -m fleetmap.experiments.reference`); a test fails when it is stale.",
        "",
    ]
    config = RunConfig()
    for table in TABLES:
        cls = type(getattr(config, table))
        comments = field_comments(cls)
        doc = _summary(cls)
        out += [
            f"## [{table}]",
            "",
            f"`{cls.__module__}.{cls.__qualname__}`. {doc}".strip(),
            "",
            "| key | type | default | unit | meaning |",
            "|---|---|---|---|---|",
        ]
        for f in dataclasses.fields(cls):
            meaning = comments.get(f.name, "").replace("|", "\\|")
            out.append(
                f"| `{f.name}` | `{_type(f)}` | `{_default(f)}` | {unit_of(f.name)} | {meaning} |"
            )
        out.append("")
    return "\n".join(out)


def _summary(cls: type) -> str:
    """A class docstring's first paragraph; none for a dataclass's generated signature."""
    doc = inspect.getdoc(cls) or ""
    if doc.startswith(f"{cls.__name__}("):
        return ""
    return doc.split("\n\n")[0].replace("\n", " ")


def undocumented_fields() -> list[str]:
    """table.key of every configuration field without a comment."""
    config = RunConfig()
    missing = []
    for table in TABLES:
        cls = type(getattr(config, table))
        comments = field_comments(cls)
        missing += [
            f"{table}.{f.name}" for f in dataclasses.fields(cls) if not comments.get(f.name)
        ]
    return missing


def metrics_reference() -> str:
    """The metrics.json reference page, Markdown."""
    out = [
        "# metrics.json",
        "",
        "What every run writes to `OUT/metrics.json`, key by key. Per-robot values are "
        "objects keyed by robot id; a robot whose agent died unplanned has `null` for the "
        "figures only it could give.",
        "",
        "This page is generated from `fleetmap.experiments.metrics_schema` "
        "(`python -m fleetmap.experiments.reference`); a test fails when a run writes a key "
        "the schema lacks, or the schema names one no run writes.",
        "",
        "| key | type | unit | meaning |",
        "|---|---|---|---|",
    ]
    for key, (kind, unit, meaning) in METRICS_SCHEMA.items():
        out.append(f"| `{key}` | {kind} | {unit} | {meaning} |")
    return "\n".join(out) + "\n"


PAGES = {"config.md": config_reference, "metrics.md": metrics_reference}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a page is stale")
    args = parser.parse_args()
    stale = []
    for name, make in PAGES.items():
        path, text = DOCS / name, make()
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(str(path))
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print(
            f"stale: {', '.join(stale)}: run python -m fleetmap.experiments.reference",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
