"""Map files: ROS map_server YAML + PGM/PNG (read and write) and fleetmap's .npz."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN

PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205
# The largest map image read: 1 km^2 at 5 cm (20,000 x 20,000 pixels). Pillow's own guard
# stops at a fifth of that, which refused real campus-sized plans.
MAX_MAP_PIXELS = 20_000 * 20_000


@dataclass(frozen=True)
class RosMap:
    """A map_server map. classes: (H, W) uint8 UNKNOWN/FREE/OCCUPIED, row 0 at the lowest y.

    origin: world pose (x [m], y [m], yaw [rad]) of the lower-left corner of pixel (row 0, col 0).
    """

    classes: np.ndarray
    resolution_m: float
    origin: tuple[float, float, float]


def read_ros_map(yaml_path: str | Path) -> RosMap:
    """Read a map_server YAML and its image; trinary/scale/raw modes, negate, thresholds.

    Raises ValueError naming the file and the field when the map is malformed.
    """
    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{yaml_path}: cannot read map YAML: {e}") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{yaml_path}: map YAML must be a mapping, got {type(meta).__name__}")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise ValueError(f"{yaml_path}: missing field '{key}'")
    res = meta["resolution"]
    if (
        isinstance(res, bool)
        or not isinstance(res, int | float)
        or not (res > 0 and math.isfinite(res))
    ):
        raise ValueError(f"{yaml_path}: resolution must be a positive number, got {res!r}")
    origin = meta["origin"]
    if (
        not isinstance(origin, list)
        or len(origin) != 3
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in origin
        )
    ):
        raise ValueError(f"{yaml_path}: origin must be [x, y, yaw], got {origin!r}")
    if origin[2] != 0:
        raise ValueError(f"{yaml_path}: rotated map origins (yaw={origin[2]}) are not supported")
    image_path = Path(meta["image"])
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    img = _open_image(yaml_path, image_path)
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise ValueError(f"{yaml_path}: unknown mode {mode!r} (trinary, scale or raw)")
    occ_t = _number(meta, "occupied_thresh", 0.65, yaml_path)
    free_t = _number(meta, "free_thresh", 0.196, yaml_path)
    negate = meta.get("negate", 0)
    if negate not in (0, 1):  # True and False are 1 and 0
        raise ValueError(f"{yaml_path}: negate must be 0 or 1, got {negate!r}")
    if not 0 <= free_t <= occ_t <= 1:
        raise ValueError(
            f"{yaml_path}: need 0 <= free_thresh <= occupied_thresh <= 1, got {free_t}, {occ_t}"
        )
    pixels = _grey_levels(img)
    # Scale mode: a transparent pixel is unknown, whatever its grey (map_server's rule).
    transparent = (
        np.asarray(img.getchannel("A")) < 255
        if mode == "scale" and "A" in img.getbands()
        else np.zeros(pixels.shape, dtype=bool)
    )
    # The class of each of the 256 grey levels, then looked up per pixel: no float image is
    # made (a 20,000 x 20,000 map would take 3.2 GB as float64).
    levels = np.arange(256, dtype=np.float64)
    if mode == "raw":
        p = levels / 100.0
    elif negate:
        p = levels / 255.0
    else:
        p = (255.0 - levels) / 255.0
    level_class = np.full(256, UNKNOWN, dtype=np.uint8)
    level_class[p > occ_t] = OCCUPIED
    level_class[p < free_t] = FREE
    classes = level_class[pixels]
    classes[transparent] = UNKNOWN
    return RosMap(np.flipud(classes).copy(), float(res), (float(origin[0]), float(origin[1]), 0.0))


def _open_image(yaml_path: Path, image_path: Path) -> Image.Image:
    """The map's image, loaded once its size is known to be within MAX_MAP_PIXELS. Pillow's
    own guard is off meanwhile (it raises at open, before the size can be read)."""
    guard, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
    try:
        img = Image.open(image_path)
        width, height = img.size
        if width * height > MAX_MAP_PIXELS:
            img.close()
            raise ValueError(
                f"{yaml_path}: image {image_path} has {width} x {height} pixels, "
                f"more than {MAX_MAP_PIXELS:,} (1 km^2 at 5 cm)"
            )
        img.load()
    except OSError as e:
        raise ValueError(f"{yaml_path}: cannot read image {image_path}: {e}") from e
    finally:
        Image.MAX_IMAGE_PIXELS = guard
    return img


def _grey_levels(img: Image.Image) -> np.ndarray:
    """The image as 8-bit grey levels. 16-bit images (Pillow's mode I, 0..65535 whatever the
    PGM's maxval) are scaled, not clipped: clipping read every wall of a 16-bit PGM as free."""
    if img.mode in ("I", "I;16", "I;16B", "I;16L"):
        wide = np.asarray(img, dtype=np.uint32)
        return ((np.clip(wide, 0, 65535) * 255 + 32767) // 65535).astype(np.uint8)
    return np.asarray(img.convert("L"), dtype=np.uint8)


def _number(meta: dict, key: str, default: float, yaml_path: Path) -> float:
    value = meta.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{yaml_path}: {key} must be a number, got {value!r}")
    return float(value)


def write_ros_map(
    yaml_path: str | Path, classes: np.ndarray, resolution_m: float, origin_xy: tuple[float, float]
) -> None:
    """Write a trinary map_server map (PGM 0 occupied, 254 free, 205 unknown) and its YAML.

    classes : (H, W) uint8, row 0 at the lowest y. free_thresh 0.196 so unknown (205,
    p = 0.196) does not reload as free.
    """
    yaml_path = Path(yaml_path)
    pgm = np.full(classes.shape, PGM_UNKNOWN, dtype=np.uint8)
    pgm[classes == FREE] = PGM_FREE
    pgm[classes == OCCUPIED] = PGM_OCCUPIED
    pgm_path = yaml_path.with_suffix(".pgm")
    Image.fromarray(np.flipud(pgm)).save(pgm_path)
    meta = {
        "image": pgm_path.name,
        "mode": "trinary",
        "resolution": float(resolution_m),
        "origin": [float(origin_xy[0]), float(origin_xy[1]), 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))


# nav_msgs/OccupancyGrid values of the classes: -1 unknown, 0 free, 100 occupied.
ROS_UNKNOWN, ROS_FREE, ROS_OCCUPIED = -1, 0, 100


def ros_occupancy(classes: np.ndarray) -> np.ndarray:
    """The int8 OccupancyGrid values of a class map (rows from the lowest y, as a ROS grid's
    rows are)."""
    out = np.full(classes.shape, ROS_UNKNOWN, np.int8)
    out[classes == FREE] = ROS_FREE
    out[classes == OCCUPIED] = ROS_OCCUPIED
    return out


def save_npz(
    path: str | Path,
    logodds: np.ndarray,
    known: np.ndarray,
    resolution_m: float,
    i0: int,
    j0: int,
    alignments: dict[str, tuple[float, float, float]],
) -> None:
    """fleetmap's lossless map file: values, known flags, lattice window and T_global_r."""
    names = sorted(alignments)
    np.savez_compressed(
        path,
        logodds=logodds,
        known=known.astype(np.uint8),
        resolution_m=resolution_m,
        i0=i0,
        j0=j0,
        robots=np.array(names),
        alignments=np.array([alignments[n] for n in names], dtype=np.float64).reshape(-1, 3),
    )


def load_npz(path: str | Path) -> dict:
    """Read a file written by save_npz into a dict of its fields."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["alignments"] = {
        str(n): tuple(float(v) for v in row)
        for n, row in zip(out.pop("robots"), out["alignments"], strict=True)
    }
    return out


def save_cells(path: str | Path, grids: dict) -> None:
    """The exact cells (value, known, and misses if any) of named grids, cropped to their known
    cells, for bit-for-bit comparison of a robot's grid with the merger's mirror of it."""
    from fleetmap.gridmap.grid import nonzero_box

    arrays = {}
    for name, g in grids.items():
        box = nonzero_box(g["known"]) if g.shape[0] else None
        r0, r1, c0, c1 = box if box is not None else (0, 0, 0, 0)
        arrays[f"{name}/origin"] = np.array([g.i0 + c0, g.j0 + r0], dtype=np.int64)
        for channel in ("value", "known", "misses"):
            if channel in g.arrays:
                arrays[f"{name}/{channel}"] = g[channel][r0:r1, c0:c1]
    np.savez_compressed(path, **arrays)


def load_cells(path: str | Path, name: str) -> dict:
    """One grid of a file written by save_cells: {"origin": (i0, j0), "value", "known",
    and "misses" if it has them}; ValueError naming the file when the grid is not in it."""
    with np.load(path) as z:
        if f"{name}/origin" not in z.files:
            raise ValueError(f"{path} holds no grid {name!r}")
        g = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(name + "/")}
    g["origin"] = (int(g["origin"][0]), int(g["origin"][1]))
    return g


def same_cells(
    a_path: str | Path, a_name: str, b_path: str | Path, b_name: str, a_value_step: int = 1
) -> dict:
    """Compare two grids saved by save_cells: {"equal": bool, "cells_differing": n,
    "max_abs_error": e}.

    Equal means the same known cells with the same values (and misses): bit for bit. With
    a_value_step k > 1, a's values are first quantized as the wire sends them (round(v/k)*k),
    so a quantized mirror b of grid a compares equal."""
    with np.load(a_path) as a, np.load(b_path) as b:
        if f"{a_name}/origin" not in a or f"{b_name}/origin" not in b:
            raise ValueError(f"{a_path} has no grid {a_name!r} or {b_path} none {b_name!r}")
        ga = {k.split("/", 1)[1]: a[k] for k in a.files if k.startswith(a_name + "/")}
        gb = {k.split("/", 1)[1]: b[k] for k in b.files if k.startswith(b_name + "/")}
    i0 = min(ga["origin"][0], gb["origin"][0])
    j0 = min(ga["origin"][1], gb["origin"][1])
    i1 = max(ga["origin"][0] + ga["known"].shape[1], gb["origin"][0] + gb["known"].shape[1])
    j1 = max(ga["origin"][1] + ga["known"].shape[0], gb["origin"][1] + gb["known"].shape[0])

    def placed(g: dict, channel: str) -> np.ndarray:
        out = np.zeros((j1 - j0, i1 - i0), dtype=np.int32)
        if channel in g:
            r, c = g["origin"][1] - j0, g["origin"][0] - i0
            h, w = g[channel].shape
            out[r : r + h, c : c + w] = g[channel]
        return out

    ka, kb = placed(ga, "known") > 0, placed(gb, "known") > 0
    differ = ka != kb
    va = placed(ga, "value")
    if a_value_step > 1:
        va = np.round(va / a_value_step).astype(np.int32) * a_value_step
    error = np.abs(va - placed(gb, "value"))[ka & kb]
    differ |= (ka & kb) & (va != placed(gb, "value"))
    differ |= (ka & kb) & (placed(ga, "misses") != placed(gb, "misses"))
    n = int(differ.sum())
    return {
        "equal": n == 0,
        "cells_differing": n,
        "max_abs_error": int(error.max()) if error.size else 0,
    }
