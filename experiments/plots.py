"""The plots of a sweep (PNG, matplotlib): coverage over time, speedup with the ideal line,
time to 90/99 % coverage, bytes against coverage, overlap and distance balance.

Lines are the combinations of the non-seed axes other than robot count (a strategy, a cell
model, ...); panels or x positions are robot counts when the sweep has that axis.
"""

from __future__ import annotations

import csv
import math
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fleetmap.experiments.analysis import ROBOTS_AXIS, speedup, time_to  # noqa: E402
from fleetmap.experiments.data import DATA_PREFIX  # noqa: E402
from fleetmap.experiments.sweep import SEED_AXIS, mean_interval  # noqa: E402


def plot_sweep(out: Path, rows: list[dict], axes: list[str]) -> list[Path]:
    """Write every plot the axes allow into OUT/plots/."""
    if not rows:
        return []
    folder = out / "plots"
    folder.mkdir(exist_ok=True)
    lines = [a for a in axes if a not in (SEED_AXIS, ROBOTS_AXIS)]
    written = [
        _coverage_over_time(folder, out, rows, lines),
        _bars(
            folder / "time_to_coverage.png",
            rows,
            lines,
            [("t90", lambda r: time_to(r, "90")), ("t99", lambda r: time_to(r, "99"))],
            "sim time [s] (never reached: max sim time)",
        ),
        _bars(
            folder / "overlap.png",
            rows,
            lines,
            [("overlap", lambda r: r["overlap_ratio"])],
            "share of known cells seen by > 1 robot",
        ),
        _bars(
            folder / "distance_balance.png",
            rows,
            lines,
            [("balance", lambda r: r["distance_balance"])],
            "shortest / longest robot path",
        ),
        _bytes_against_coverage(folder, out, rows, lines),
    ]
    if ROBOTS_AXIS in axes:
        written.append(speedup_plot(folder, rows, axes, lines))
    if CAP_AXIS in axes:
        written.append(_rate_over_time(folder / "link_rate_over_time.png", out, rows))
        written.append(
            _against_axis(
                folder / "t95_against_cap.png",
                rows,
                axes,
                CAP_AXIS,
                [("time to 95 % coverage [s]", lambda r: time_to(r))],
            )
        )
    if LOSS_AXIS in axes:
        written.append(
            _against_axis(
                folder / "quality_against_loss.png",
                rows,
                axes,
                LOSS_AXIS,
                [
                    ("coverage", lambda r: r["coverage"]),
                    ("occupied precision", lambda r: r["occ_precision"]),
                    ("wall recall", lambda r: r["wall_recall"]),
                ],
            )
        )
    return [p for p in written if p is not None]


CAP_AXIS = "link.cap_bytes_per_s"
LOSS_AXIS = "link.loss"


def _rate_over_time(path: Path, out: Path, rows: list[dict]) -> Path | None:
    """Uplink bytes (payload + overhead) per sim second of each robot, one panel per cap: the
    first run (in table order) at each cap, with the cap drawn."""
    caps = sorted({r[CAP_AXIS] for r in rows}, key=lambda v: -math.inf if not v else -v)
    picked = [next(r for r in rows if r[CAP_AXIS] == cap) for cap in caps]
    tables = []
    for r in picked:
        f = out / str(r["run_dir"]) / "link_timeline.csv"
        if f.exists():
            with f.open(newline="") as fh:
                tables.append((r, list(csv.DictReader(fh))))
    if not tables:
        return None
    fig, axs = plt.subplots(
        1, len(tables), figsize=(4.2 * len(tables), 3.2), squeeze=False, sharey=True
    )
    for ax, (r, data) in zip(axs[0], tables, strict=True):
        t = np.array([float(d["t_s"]) for d in data])
        for key in [k for k in data[0] if k.startswith("up:")]:
            ax.plot(t, [float(d[key]) / 1000 for d in data], lw=0.8, label=key[3:])
        if r[CAP_AXIS]:
            ax.axhline(r[CAP_AXIS] / 1000, color="k", ls="--", lw=1, label="cap")
        ax.set_title(
            ", ".join(f"{a.split('.')[-1]}={r[a]}" for a in (CAP_AXIS, LOSS_AXIS) if a in r),
            fontsize=8,
        )
        ax.set_xlabel("sim time [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    axs[0][0].set_ylabel("uplink kB per sim second (with overhead)")
    return _save(fig, path)


def _named_label(row: dict, axes: list[str]) -> str:
    """ "robots=3 range_m=10.0": the row's values of axes, named by their last key part."""
    return " ".join(f"{a.split('.')[-1]}={row.get(a)}" for a in axes) or "all"


def _axis_label(axis: str, value) -> str:
    if axis == CAP_AXIS:
        return "unlimited" if not value else f"{value / 1000:g} kB/s"
    if axis == LOSS_AXIS:
        return f"{100 * value:g} %"
    return str(value)


def _against_axis(path: Path, rows: list[dict], axes: list[str], x_axis: str, panels: list) -> Path:
    """One panel per metric: its mean and 95 % t-interval over seeds at each value of x_axis
    (in the sweep's order), one line per combination of the other non-seed axes."""
    xs = list(dict.fromkeys(r[x_axis] for r in rows))
    if x_axis == CAP_AXIS:  # unlimited first, then tighter caps
        xs.sort(key=lambda v: -math.inf if not v else -v)
    others = [a for a in axes if a not in (SEED_AXIS, x_axis)]
    fig, axs = plt.subplots(1, len(panels), figsize=(4.8 * len(panels), 3.6), squeeze=False)
    for ax, (ylabel, value) in zip(axs[0], panels, strict=True):
        for label in sorted({_named_label(r, others) for r in rows}):
            stats = [
                mean_interval(
                    [value(r) for r in rows if r[x_axis] == x and _named_label(r, others) == label]
                )
                for x in xs
            ]
            mean = np.array([s[0] if s[0] is not None else np.nan for s in stats])
            lo = np.array(
                [s[2] if s[2] is not None else m for s, m in zip(stats, mean, strict=True)]
            )
            hi = np.array(
                [s[3] if s[3] is not None else m for s, m in zip(stats, mean, strict=True)]
            )
            ax.errorbar(
                range(len(xs)),
                mean,
                yerr=[mean - lo, hi - mean],
                marker="o",
                capsize=3,
                label=label,
            )
        ax.set_xticks(range(len(xs)), [_axis_label(x_axis, x) for x in xs])
        ax.set_xlabel(x_axis)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.suptitle("mean, error bar = 95 % t-interval over seeds", fontsize=9)
    return _save(fig, path)


def _label(row: dict, lines: list[str]) -> str:
    return " ".join(_short(row.get(a)) for a in lines) or "all"


def _labels(rows: list[dict], lines: list[str]) -> list[str]:
    """The rows' distinct labels, ordered by their axis values: numbers by value (a weight of
    6 before 12, where text order puts "12.0" first), the rest as text."""

    def key(value: object) -> tuple:
        number = isinstance(value, int | float) and not isinstance(value, bool)
        return (0, float(value), "") if number else (1, 0.0, str(value))

    order = {}
    for r in rows:
        order.setdefault(_label(r, lines), tuple(key(r.get(a)) for a in lines))
    return sorted(order, key=order.__getitem__)


def _short(value: object) -> str:
    """A value for a legend: a world file without its "data:" prefix and ".yaml" suffix
    ("floorplans/stage_bitmaps/autolab"), so the lines keep apart and the legend stays small."""
    text = str(value)
    return text.removeprefix(DATA_PREFIX).removesuffix(".yaml") if text.endswith(".yaml") else text


def _robots(row: dict) -> int:
    return int(row.get(ROBOTS_AXIS) or 0)


def _timeline(out: Path, row: dict) -> dict[str, np.ndarray] | None:
    path = out / str(row["run_dir"]) / "timeline.csv"
    if not path.exists():
        return None
    with path.open(newline="") as f:
        data = list(csv.DictReader(f))
    if not data:
        return None
    return {
        k: np.array([float(d[k]) for d in data])
        for k in ("t_s", "coverage", "bytes_up", "bytes_down")
    }


def _coverage_over_time(folder: Path, out: Path, rows: list[dict], lines: list[str]) -> Path:
    counts = sorted({_robots(r) for r in rows})
    fig, axs = plt.subplots(
        1, len(counts), figsize=(4.5 * len(counts), 3.6), squeeze=False, sharey=True
    )
    labels = _labels(rows, lines)
    for ax, n in zip(axs[0], counts, strict=True):
        for label in labels:
            members = [r for r in rows if _robots(r) == n and _label(r, lines) == label]
            curves = [c for r in members if (c := _timeline(out, r)) is not None]
            if not curves:
                continue
            t_end = max(c["t_s"][-1] for c in curves)
            grid = np.arange(0.0, t_end + 1.0, 1.0)
            # A finished run keeps its last coverage (it ended explored or at the stop).
            ys = np.array([np.interp(grid, c["t_s"], c["coverage"]) for c in curves])
            mean = ys.mean(axis=0)
            ax.plot(grid, mean, label=f"{label} (n={len(curves)})")
            if len(curves) > 1:
                ax.fill_between(grid, ys.min(axis=0), ys.max(axis=0), alpha=0.15)
        ax.set_title(f"{n} robot{'s' if n != 1 else ''}" if n else "")
        ax.set_xlabel("sim time [s]")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # none when the runs' folders are not here
            ax.legend(fontsize=6, loc="lower right")  # coverage is low early only: corner free
        else:
            ax.text(
                0.5,
                0.5,
                "no run folders (timeline.csv) here",
                ha="center",
                transform=ax.transAxes,
                fontsize=8,
            )
    axs[0][0].set_ylabel("coverage (mean, band = min..max over seeds)")
    return _save(fig, folder / "coverage_over_time.png")


def _bars(path: Path, rows: list[dict], lines: list[str], series: list, ylabel: str) -> Path:
    counts = sorted({_robots(r) for r in rows})
    labels = _labels(rows, lines)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.2 * len(counts) * len(labels)), 3.6))
    width = 0.8 / (len(labels) * len(series))
    x = np.arange(len(counts))
    k = 0
    for name, value in series:
        for label in labels:
            stats = [
                mean_interval(
                    [value(r) for r in rows if _robots(r) == n and _label(r, lines) == label]
                )
                for n in counts
            ]
            means = [s[0] if s[0] is not None else np.nan for s in stats]
            err = [(s[0] - s[2]) if s[2] is not None else 0.0 for s in stats]
            ax.bar(
                x + (k + 0.5) * width - 0.4,
                means,
                width,
                yerr=err,
                capsize=2,
                label=f"{name} {label}" if len(series) > 1 else label,
            )
            k += 1
    ax.set_xticks(x, [f"{n} robots" if n else "" for n in counts])
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("mean, error bar = 95 % t-interval over seeds", fontsize=9)
    return _save(fig, path)


def _bytes_against_coverage(folder: Path, out: Path, rows: list[dict], lines: list[str]) -> Path:
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    order = _labels(rows, lines)
    for line, n in sorted(
        {(_label(r, lines), _robots(r)) for r in rows},
        key=lambda pair: (order.index(pair[0]), pair[1]),
    ):
        label = f"{line} N={n}"
        members = [r for r in rows if _robots(r) == n and _label(r, lines) == line]
        levels = np.linspace(0.05, 0.99, 48)
        per_run = []
        for r in members:
            c = _timeline(out, r)
            if c is None:
                continue
            total = (c["bytes_up"] + c["bytes_down"]) / 1000.0
            reached = np.maximum.accumulate(c["coverage"])
            per_run.append(
                np.where(levels <= reached[-1], np.interp(levels, reached, total), np.nan)
            )
        if per_run:
            with warnings.catch_warnings():  # levels no run reached are NaN: not drawn
                warnings.simplefilter("ignore", RuntimeWarning)
                ax.plot(np.nanmean(np.array(per_run), axis=0), levels, label=label)
    ax.set_xlabel("fleet payload bytes, both directions [kB]")
    ax.set_ylabel("coverage")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    return _save(fig, folder / "bytes_against_coverage.png")


def speedup_plot(folder: Path, rows: list[dict], axes: list[str], lines: list[str]) -> Path | None:
    """FOLDER/speedup.png (speedup against robots, one line per combination of the lines
    axes, with the ideal line), or None without 1-robot runs."""
    table = speedup(rows, axes)
    if not table:  # no 1-robot runs to divide by: an empty plot would say nothing
        return None
    fig, ax = plt.subplots(figsize=(5.0, 3.8))
    counts = sorted({t["robots"] for t in table})
    for label in _labels(table, lines):
        pts = [t for t in table if _label(t, lines) == label]
        n = [t["robots"] for t in pts]
        mean = np.array([t["speedup_t95_mean"] for t in pts], dtype=float)
        lo = np.array([t["ci95_lo"] if t["ci95_lo"] is not None else np.nan for t in pts])
        hi = np.array([t["ci95_hi"] if t["ci95_hi"] is not None else np.nan for t in pts])
        ax.errorbar(n, mean, yerr=[mean - lo, hi - mean], marker="o", capsize=3, label=label)
    ax.plot(counts, counts, "k--", lw=1, label="ideal")
    ax.set_xlabel("robots")
    ax.set_ylabel("speedup of time to 95 % coverage")
    ax.set_xticks(counts)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, folder / "speedup.png")


def _save(fig, path: Path) -> Path:
    """Write the figure as PNG (path) and as SVG beside it, for papers."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    fig.savefig(path.with_suffix(".svg"))
    plt.close(fig)
    return path
