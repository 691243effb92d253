"""Map exports beyond the run's own files: a map resampled into the world frame, and the
probability (map_server "scale") image beside the trinary one.

In scale mode map_server (nav2) reads a pixel as occupied above occupied_thresh, free below
free_thresh, as a graded occupancy in between, and as unknown only where the image is
transparent; so the scale image is a grey + alpha PNG whose never-seen cells are transparent.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from fleetmap.gridmap.cells import FREE, LOGODDS, OCCUPIED, UNKNOWN
from fleetmap.gridmap.scoring import world_cells_in_map
from fleetmap.gridmap.transform import Pose2, apply

# Scale-mode grey levels (map_server: p = (255 - grey) / 255; occupied when p > 0.65, free
# when p < 0.40). Each class keeps its cells' probabilities inside these bounds, so the image
# reloads as exactly the classes of the classify rule (docs/concepts.md: Cells) when read by
# the thresholds.
SCALE_OCCUPIED_THRESH, SCALE_FREE_THRESH = 0.65, 0.40
GREY_OCCUPIED_MAX = 89  # p = 0.651
GREY_FREE_MIN = 154  # p = 0.396
GREY_NEVER_SEEN = 128  # p = 0.498, between the thresholds; and transparent


def world_window(
    shape: tuple[int, int], res_m: float, i0: int, j0: int, T_world_map: Pose2
) -> tuple[int, int, int, int]:
    """(i0, j0, h, w) of the world-frame lattice window (same resolution) that holds every
    cell of an (H, W) map window whose first cell is map lattice cell (i0, j0)."""
    h, w = shape
    corners = [
        apply(T_world_map, (i0 + di) * res_m, (j0 + dj) * res_m) for di in (0, w) for dj in (0, h)
    ]
    xs, ys = [c[0] for c in corners], [c[1] for c in corners]
    wi0, wj0 = math.floor(min(xs) / res_m + 1e-9), math.floor(min(ys) / res_m + 1e-9)
    wi1, wj1 = math.ceil(max(xs) / res_m - 1e-9), math.ceil(max(ys) / res_m - 1e-9)
    return wi0, wj0, wj1 - wj0, wi1 - wi0


def to_world(
    values: np.ndarray, known: np.ndarray, res_m: float, i0: int, j0: int, T_world_map: Pose2
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The map's values and known flags at every cell centre of the world-frame window that
    holds it (nearest cell; never seen outside the map). Returns (values, known, i0, j0) with
    (i0, j0) the window's first world lattice cell. An identity frame returns a copy."""
    wi0, wj0, h, w = world_window(values.shape, res_m, i0, j0, T_world_map)
    gi, gj = world_cells_in_map(h, w, res_m, wi0, wj0, T_world_map, res_m)
    col, row = gi - i0, gj - j0
    mh, mw = values.shape
    inside = (row >= 0) & (row < mh) & (col >= 0) & (col < mw)
    out_v = np.zeros((h, w), dtype=values.dtype)
    out_k = np.zeros((h, w), dtype=bool)
    out_v[inside] = values[row[inside], col[inside]]
    out_k[inside] = known[row[inside], col[inside]] > 0
    return out_v, out_k, wi0, wj0


def scale_grey(values: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """Grey levels of log-odds units (integers; p = 1 / (1 + e^-l)), each class held inside its
    map_server threshold band.

    The grey of each value from its lowest to its highest comes from a table made with the C
    library's exp (math.exp): NumPy's own exp takes an AVX-512 path where the CPU has one, and
    a grey could then differ by one between machines where 255 (1 - p) falls at a rounding
    edge."""
    values = np.asarray(values)
    if not np.issubdtype(values.dtype, np.integer):
        raise TypeError(f"scale_grey needs integer log-odds units, got {values.dtype}")
    lo = int(values.min(initial=0))
    hi = int(values.max(initial=0))
    # exp(700) is about 1e304, so p is below 1e-304 there: grey 255, as with inf.
    table = np.array(
        [
            round(
                255.0 * (1.0 - 1.0 / (1.0 + math.exp(min(-v / LOGODDS.units_per_logodds, 700.0))))
            )
            for v in range(lo, hi + 1)
        ],
        dtype=np.int64,
    )
    grey = table[values.astype(np.int64) - lo]
    out = np.clip(grey, GREY_OCCUPIED_MAX + 1, GREY_FREE_MIN - 1)
    out[classes == OCCUPIED] = np.minimum(grey, GREY_OCCUPIED_MAX)[classes == OCCUPIED]
    out[classes == FREE] = np.maximum(grey, GREY_FREE_MIN)[classes == FREE]
    return out.astype(np.uint8)


def write_scale_map(
    yaml_path: str | Path,
    values: np.ndarray,
    known: np.ndarray,
    classes: np.ndarray,
    resolution_m: float,
    origin_xy: tuple[float, float],
) -> None:
    """A map_server "scale" map: the cells' occupancy probabilities as grey levels (row 0 at
    the lowest y) in a PNG whose never-seen cells are transparent, with thresholds under
    which it reloads as classes."""
    yaml_path = Path(yaml_path)
    grey = scale_grey(values, classes)
    never_seen = (classes == UNKNOWN) & ~(known > 0)
    grey[never_seen] = GREY_NEVER_SEEN
    alpha = np.where(never_seen, 0, 255).astype(np.uint8)
    png_path = yaml_path.with_suffix(".png")
    Image.fromarray(np.flipud(np.stack([grey, alpha], axis=-1))).save(png_path)  # "LA"
    meta = {
        "image": png_path.name,
        "mode": "scale",
        "resolution": float(resolution_m),
        "origin": [float(origin_xy[0]), float(origin_xy[1]), 0.0],
        "negate": 0,
        "occupied_thresh": SCALE_OCCUPIED_THRESH,
        "free_thresh": SCALE_FREE_THRESH,
    }
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))
