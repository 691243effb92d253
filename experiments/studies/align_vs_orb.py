"""fleetmap's map alignment against an ORB + RANSAC merge in the style of m-explore's map_merge,
side by side on the same pairs of real map pieces cut from the shared laser logs.

Each log is mapped whole with its corrected poses (the replay reference). Two rectangular
pieces are cut from its known area, A and B, each 60 % of its width; B is shifted so that it
overlaps A by 100 % down to 30 % of A's width, and re-expressed in a frame rotated by 0 to
180 deg, so the true T_A_B is known. Both methods get A and B as occupancy grids only.

- fleetmap: merger.clusters.gated_match, one attempt with the merger's gate (score, margin,
  overlap, occupied/free agreement); the merger itself also waits for 3 consistent estimates.
- ORB: map_merge's pipeline, as cv::detail does it: ORB features on the trinary map image,
  best-of-2-nearest matching (ratio 0.7), estimateAffinePartial2D with RANSAC, and accepted
  when inliers / (8 + 0.3 x matches) exceeds 1.0 (map_merge's estimation_confidence).

A match is correct within 0.5 m and 5 deg of the truth and wrong otherwise (the metric of
wrong merges); times are CPU seconds per pair. OpenCV is needed here only:
pip install opencv-python-headless.

    python -m fleetmap.experiments.studies.align_vs_orb  ->  experiments/results/align_vs_orb/
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from fleetmap.experiments.data import data_dir
from fleetmap.experiments.replay import reference_map
from fleetmap.experiments.studies.common import write_csv
from fleetmap.gridmap.cells import FREE, OCCUPIED, classify
from fleetmap.gridmap.grid import Grid
from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle
from fleetmap.gridmap.warp import box_in_frame, warp_box
from fleetmap.merger.clusters import gated_match
from fleetmap.merger.config import MergerConfig
from fleetmap.sim.carmen import read_carmen
from fleetmap.sim.log_player import carmen_laser_log

OUT = Path(__file__).resolve().parents[1] / "results" / "align_vs_orb"
LOGS = {
    "intel": "intel/intel-corrected.log.gz",
    "aces": "aces/aces-corrected.log.gz",
    "freiburg-079": "freiburg-079/freiburg-079-corrected.log.gz",
}
OVERLAPS = (1.0, 0.8, 0.6, 0.45, 0.3)
ROTATIONS_DEG = (0.0, 30.0, 90.0, 135.0, 180.0)
PIECE_SHARE = 0.6
CORRECT_M, CORRECT_RAD = 0.5, math.radians(5.0)
LOG_CAP_M = 30.0


def pieces(ref: Grid, overlap: float, rotation_rad: float) -> tuple[Grid, Grid, Pose2]:
    """Pieces A (reference frame) and B (its own rotated frame) and the true T_A_B."""
    rows, cols = np.nonzero(ref["known"])
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    width = int((c1 - c0) * PIECE_SHARE)
    shift = int(round(width * (1.0 - overlap)))
    a = _cut(ref, r0, r1, c0, c0 + width)
    b_ref = _cut(ref, r0, r1, c0 + shift, c0 + shift + width)
    res = ref.spec.resolution_m
    centre = ((ref.i0 + c0 + shift + width / 2) * res, (ref.j0 + (r0 + r1) / 2) * res)
    T_ref_B = (centre[0], centre[1], rotation_rad)
    return a, _express(b_ref, invert(T_ref_B)), T_ref_B  # A's frame is the reference frame


def _cut(ref: Grid, r0: int, r1: int, c0: int, c1: int) -> Grid:
    return Grid.of_arrays(
        ref.spec,
        ref.i0 + c0,
        ref.j0 + r0,
        value=ref["value"][r0:r1, c0:c1].copy(),
        known=ref["known"][r0:r1, c0:c1].copy(),
    )


def _express(src: Grid, T_dst_src: Pose2) -> Grid:
    """The grid re-expressed in another frame (nearest cell centre)."""
    res = src.spec.resolution_m
    i0, j0, i1, j1 = box_in_frame(T_dst_src, res, *src.bounds)
    h, w = j1 - j0, i1 - i0
    value, known = np.zeros((h, w), np.int16), np.zeros((h, w), np.uint8)
    warp_box(src, T_dst_src, value, known, i0, j0, (0, h), (0, w))
    return Grid.of_arrays(src.spec, i0, j0, value=value, known=known)


def orb_match(target: Grid, source: Grid) -> tuple[Pose2 | None, dict]:
    """map_merge's ORB + RANSAC estimate of T_target_source, or None when not confident."""
    import cv2

    def image(g: Grid) -> np.ndarray:
        cls = classify(g["value"], g["known"])
        img = np.full(cls.shape, 205, np.uint8)  # map_server's unknown grey
        img[cls == FREE] = 254
        img[cls == OCCUPIED] = 0
        return img

    orb = cv2.ORB_create(nfeatures=1500)
    kt, dt = orb.detectAndCompute(image(target), None)
    ks, ds = orb.detectAndCompute(image(source), None)
    info = {"features": [len(kt), len(ks)], "matches": 0, "inliers": 0, "confidence": 0.0}
    if dt is None or ds is None or len(kt) < 3 or len(ks) < 3:
        return None, info
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(ds, dt, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.7 * p[1].distance]
    info["matches"] = len(good)
    if len(good) < 3:
        return None, info
    src = np.float32([ks[m.queryIdx].pt for m in good])
    dst = np.float32([kt[m.trainIdx].pt for m in good])
    M, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=3.0)
    if M is None:
        return None, info
    n_in = int(inliers.sum())
    info["inliers"] = n_in
    info["confidence"] = n_in / (8 + 0.3 * len(good))
    if info["confidence"] <= 1.0:
        return None, info
    return _metric(M, target, source), info


def _metric(M: np.ndarray, target: Grid, source: Grid) -> Pose2:
    """Pixel affine (x = column, y = row, both grids row 0 at the lowest y) to T_target_source
    in metres; the scale OpenCV allows is dropped."""
    res = target.spec.resolution_m
    theta = math.atan2(M[1, 0], M[0, 0])

    def to_target(x_m: float, y_m: float) -> tuple[float, float]:
        px = np.array([x_m / res - source.i0 - 0.5, y_m / res - source.j0 - 0.5])
        q = M[:, :2] @ px + M[:, 2]
        return (q[0] + target.i0 + 0.5) * res, (q[1] + target.j0 + 0.5) * res

    tx, ty = to_target(0.0, 0.0)
    return tx, ty, theta


def error(T: Pose2, truth: Pose2) -> tuple[float, float]:
    d = compose(invert(truth), T)
    return math.hypot(d[0], d[1]), abs(wrap_angle(d[2]))


def run_pair(
    log: str, ref: Grid, overlap: float, rotation_deg: float, config: MergerConfig
) -> list[dict]:
    a, b, truth = pieces(ref, overlap, math.radians(rotation_deg))
    rows = []
    for method in ("fleetmap", "orb"):
        t0 = time.process_time()
        if method == "fleetmap":
            m = gated_match(a, b, config)
            T = m.T if m is not None and not m.reason else None
            detail = {"reason": "too_little_mapped" if m is None else m.reason or "accepted"}
        else:
            T, info = orb_match(a, b)
            detail = {"reason": "accepted" if T is not None else "confidence", **info}
        cpu_s = time.process_time() - t0
        err_m, err_rad = error(T, truth) if T is not None else (None, None)
        correct = T is not None and err_m <= CORRECT_M and err_rad <= CORRECT_RAD
        rows.append(
            {
                "log": log,
                "overlap": overlap,
                "rotation_deg": rotation_deg,
                "method": method,
                "accepted": T is not None,
                "correct": correct,
                "wrong": T is not None and not correct,
                "error_m": None if err_m is None else round(err_m, 4),
                "error_deg": None if err_rad is None else round(math.degrees(err_rad), 3),
                "cpu_s": round(cpu_s, 3),
                "detail": json.dumps(detail),
            }
        )
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    for method in ("fleetmap", "orb"):
        for overlap in OVERLAPS:
            sel = [r for r in rows if r["method"] == method and r["overlap"] == overlap]
            if not sel:
                continue
            out.append(
                {
                    "method": method,
                    "overlap": overlap,
                    "pairs": len(sel),
                    "accepted": sum(r["accepted"] for r in sel),
                    "correct": sum(r["correct"] for r in sel),
                    "wrong": sum(r["wrong"] for r in sel),
                    "cpu_s_median": round(float(np.median([r["cpu_s"] for r in sel])), 3),
                }
            )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    config = MergerConfig()
    rows = []
    for log in args.logs:
        # No-returns clear to the cap, as when the committed table was made (overlaps are
        # shares of the known extent, which that free space widens).
        ref = reference_map(
            carmen_laser_log(read_carmen(data_dir() / "laser" / LOGS[log]), 1, "corrected"),
            LOG_CAP_M,
            (0.0, 0.0, 0.0),
            LOG_CAP_M,
        )
        for overlap in OVERLAPS:
            for rot in ROTATIONS_DEG:
                rows += run_pair(log, ref, overlap, rot, config)
                marks = {
                    r["method"]: "ok" if r["correct"] else "WRONG" if r["wrong"] else "-"
                    for r in rows[-2:]
                }
                print(log, overlap, rot, marks, flush=True)
    write_csv(args.out / "pairs.csv", rows)
    summary = summarise(rows)
    write_csv(args.out / "summary.csv", summary)
    for s in summary:
        print(s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
