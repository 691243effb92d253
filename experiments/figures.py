"""Figures of runs for papers: the merged map with a legend of its classes and robots outside
the map, a scale bar and a caption line of the run's facts, as PNG and SVG; and several runs'
maps side by side (`fleetmap figure RUN...`)."""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from fleetmap.gridmap.cells import FREE, OCCUPIED, classify
from fleetmap.gridmap.mapio import load_npz
from fleetmap.gridmap.transform import Pose2, compose, invert

# Grey levels of the classes (matplotlib's "gray": 0 black, 1 white).
CLASS_SHADES = {"occupied": 0.0, "free": 1.0, "unknown": 0.75}
FORMATS = (".png", ".svg")  # every figure is written in each


@dataclass(frozen=True)
class MapPicture:
    """What a map figure shows: the classes (rows from the lowest y) on a lattice window, and
    each robot's true path in the world frame, drawn in the map's (global) frame."""

    classes: np.ndarray
    resolution_m: float
    i0: int
    j0: int
    paths: dict[str, np.ndarray]
    T_world_global: Pose2 = (0.0, 0.0, 0.0)
    caption: str = ""


def caption_of(metrics: dict, strategy: str | None = None) -> str:
    """The run's facts in one line: world, robots, strategy, sim time, coverage."""
    robots = metrics.get("robots", [])
    parts = [
        str(metrics.get("world", "")),
        f"{len(robots)} robot{'s' if len(robots) != 1 else ''}",
        strategy or metrics.get("strategy", ""),
        f"{metrics.get('sim_time_s', 0.0):.1f} s sim ({metrics.get('end_reason', '')})",
    ]
    coverage = (metrics.get("map_quality") or {}).get("coverage")
    if coverage is not None:
        parts.append(f"coverage {coverage:.3f}")
    return " · ".join(p for p in parts if p)


def draw(ax, picture: MapPicture) -> list:
    """Draw the map, the paths (a dot at each start) and a scale bar on ax; returns the legend
    handles (the classes, then the robots)."""
    p = picture
    img = np.full(p.classes.shape, CLASS_SHADES["unknown"])
    img[p.classes == FREE] = CLASS_SHADES["free"]
    img[p.classes == OCCUPIED] = CLASS_SHADES["occupied"]
    h, w = p.classes.shape
    res = p.resolution_m
    extent = (p.i0 * res, (p.i0 + w) * res, p.j0 * res, (p.j0 + h) * res)
    ax.imshow(
        img, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent, interpolation="nearest"
    )
    handles = [
        Patch(facecolor=str(CLASS_SHADES[name]), edgecolor="0.4", label=name)
        for name in ("occupied", "free", "unknown")
    ]
    T = invert(p.T_world_global)
    for robot, path in p.paths.items():
        pts = np.array([compose(T, tuple(q))[:2] for q in path[::5]]).reshape(-1, 2)
        if not len(pts):
            continue
        (line,) = ax.plot(pts[:, 0], pts[:, 1], lw=1.2, label=robot)
        ax.plot(pts[0, 0], pts[0, 1], "o", ms=5, color=line.get_color())
        handles.append(line)
    ax.add_artist(
        AnchoredSizeBar(
            ax.transData,
            _scale_m(w * res),
            f"{_scale_m(w * res):g} m",
            "lower left",
            pad=0.4,
            frameon=True,
            size_vertical=max(res, (h * res) / 150),
        )
    )
    ax.set_xlabel("x [m] (global frame)")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    return handles


def _scale_m(width_m: float) -> float:
    """A round scale-bar length, about a fifth of the map's width."""
    target = max(width_m / 5, 1e-3)
    power = 10 ** math.floor(math.log10(target))
    return max(s * power for s in (1, 2, 5) if s * power <= target)


def write_map_figure(path: Path, picture: MapPicture) -> list[Path]:
    """The map figure of one run, legend outside the map, caption below; written as PNG and
    SVG (path's suffix is replaced). Returns the files."""
    h, w = picture.classes.shape
    fig = Figure(figsize=(10.5, 9.0 * h / max(w, 1) + 1.2), dpi=110)
    ax = fig.add_subplot()
    handles = draw(ax, picture)
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    if picture.caption:
        fig.text(0.01, 0.01, picture.caption, fontsize=9, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.04 if picture.caption else 0, 1, 1))
    return _save_all(fig, path)


def write_runs_figure(path: Path, pictures: list[MapPicture], titles: list[str]) -> list[Path]:
    """Several runs' maps side by side, each titled and captioned, one legend of the classes
    and robots outside them; PNG and SVG."""
    if not pictures:
        raise ValueError("fleetmap figure: no runs given")
    n = len(pictures)
    aspect = max(p.classes.shape[0] / max(p.classes.shape[1], 1) for p in pictures)
    fig = Figure(figsize=(4.8 * n + 1.6, 4.8 * aspect + 1.4), dpi=110)
    axes = fig.subplots(1, n, squeeze=False)[0]
    handles: dict[str, object] = {}
    for ax, picture, title in zip(axes, pictures, titles, strict=True):
        for handle in draw(ax, picture):
            handles.setdefault(handle.get_label(), handle)
        ax.set_title(title, fontsize=9)
        if picture.caption:
            ax.text(
                0.0, -0.16, picture.caption, transform=ax.transAxes, fontsize=7, va="top", wrap=True
            )
    fig.legend(
        handles=list(handles.values()), loc="upper left", bbox_to_anchor=(0.9, 0.95), fontsize=8
    )
    fig.tight_layout(rect=(0, 0.05, 0.89, 1))
    return _save_all(fig, path)


def run_picture(run_dir: Path) -> MapPicture:
    """The map picture of a finished run's folder (map.npz, nodes/trajectories.npz,
    metrics.json, config.toml); ValueError naming the file that is missing or bad."""
    files = {
        "map": run_dir / "map.npz",
        "paths": run_dir / "nodes" / "trajectories.npz",
        "metrics": run_dir / "metrics.json",
        "config": run_dir / "config.toml",
    }
    for f in files.values():
        if not f.is_file():
            raise ValueError(f"{f}: no such file (is {run_dir} a finished run's folder?)")
    try:
        m = load_npz(files["map"])
        with np.load(files["paths"]) as z:
            paths = {r: z[r] for r in z.files}
        metrics = json.loads(files["metrics"].read_text())
        run = tomllib.loads(files["config"].read_text()).get("run", {})
    except (OSError, ValueError, KeyError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{run_dir}: cannot read the run: {e}") from e
    from fleetmap.experiments.outputs import crop_to_known  # outputs draws with this module

    starts = run.get("starts") or []
    known = run.get("known_starts", True)
    T_world_global = (0.0, 0.0, 0.0) if known or not starts else tuple(starts[0])
    classes, i0, j0 = crop_to_known(
        classify(m["logodds"], m["known"]), m["known"], int(m["i0"]), int(m["j0"])
    )
    return MapPicture(
        classes,
        float(m["resolution_m"]),
        i0,
        j0,
        paths,
        T_world_global,
        caption_of(metrics),
    )


def _save_all(fig: Figure, path: Path) -> list[Path]:
    path.parent.mkdir(parents=True, exist_ok=True)
    out = []
    with matplotlib.rc_context({"svg.fonttype": "none"}):  # SVG text stays text, editable
        for suffix in FORMATS:
            target = path.with_suffix(suffix)
            fig.savefig(target)
            out.append(target)
    return out
