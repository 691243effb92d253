"""The README's two pictures, from one run of the README's first command.

    python -m fleetmap.experiments.studies.readme_figures [--out out/readme]

Runs `fleetmap run --robots 3` (the defaults), then writes `docs/images/merged_map.png` (the run's
map.png: merged map and each robot's path) and `docs/images/coverage.png` (coverage, occupied
precision and wall recall over sim time, from timeline.csv).
"""

from __future__ import annotations

import argparse
import csv
import shutil
from pathlib import Path

from fleetmap.experiments.api import run

IMAGES = Path(__file__).resolve().parents[2] / "docs" / "images"


def coverage_plot(timeline: Path, out: Path) -> Path:
    """Coverage, occupied precision and wall recall against sim time, as PNG and SVG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(timeline) as f:
        rows = list(csv.DictReader(f))
    t_s = [float(r["t_s"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 3.2), dpi=120)
    for column, label in (
        ("coverage", "coverage"),
        ("occ_precision", "occupied precision"),
        ("wall_recall", "wall recall"),
    ):
        ax.plot(t_s, [float(r[column]) for r in rows], label=label)
    ax.set_xlabel("sim time [s]")
    ax.set_ylim(0.0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("3 robots, default office (30 x 20 m), default noise", fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    fig.savefig(out.with_suffix(".svg"))
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/readme"))
    args = parser.parse_args()
    result = run(None, progress=True, run={"robots": ["r0", "r1", "r2"], "out_dir": str(args.out)})
    IMAGES.mkdir(parents=True, exist_ok=True)
    shutil.copy(result.out_dir / "map.png", IMAGES / "merged_map.png")
    coverage_plot(result.out_dir / "timeline.csv", IMAGES / "coverage.png")
    print(f"wrote {IMAGES / 'merged_map.png'} and {IMAGES / 'coverage.png'}")


if __name__ == "__main__":
    main()
