"""The monitor: mirrors the merger's global map stream and scores it against the truth every
sim second (coverage, occupied precision, wall recall, false free).

The merger never sees the truth; the orchestrator does, through this mirror.
"""

from __future__ import annotations

import numpy as np

from fleetmap.gridmap.cells import UNKNOWN, classify
from fleetmap.gridmap.grid import Grid, GridSpec
from fleetmap.gridmap.scoring import Scorer, TruthRaster, truth_cells_in_map
from fleetmap.gridmap.transform import Pose2
from fleetmap.transport.messages import MapUpdate


class StreamedMap:
    """The merger's global map, mirrored from its map stream (the changed cells of each
    update), in the global frame."""

    def __init__(self, resolution_m: float):
        self.grid = Grid(GridSpec(resolution_m), {"value": (np.int16, 0), "known": (np.uint8, 0)})
        self.last_stats: dict[str, list] = {}

    def classes(self) -> np.ndarray:
        """The mirrored map's classes over its window."""
        return classify(self.grid["value"], self.grid["known"])

    def apply(self, update: MapUpdate) -> None:
        g = self.grid
        g.ensure(
            update.i_min,
            update.j_min,
            update.i_min + update.width - 1,
            update.j_min + update.height - 1,
        )
        jj, ii = np.divmod(update.index, update.width)
        rr, cc = g.to_index(ii + update.i_min, jj + update.j_min)
        g["value"][rr, cc] = update.value
        g["known"][rr, cc] = update.known
        self.last_stats = update.stats

    def fleet(self) -> dict:
        """Fleet bytes up and down so far and the robots' states, from the last update."""
        stats = self.last_stats
        return {
            "bytes_up": sum(int(v[0]) for v in stats.values()),
            "bytes_down": sum(int(v[1]) for v in stats.values()),
            "states": " ".join(f"{r}:{v[2]}" for r, v in sorted(stats.items())),
        }


class MapMirror(StreamedMap):
    """The mirrored map's classes on a raster in another frame (the truth's; a replay's
    reference map)."""

    def __init__(self, resolution_m: float, raster: TruthRaster, T_raster_global: Pose2):
        super().__init__(resolution_m)
        # Lattice cell (in the global frame) of every raster cell centre.
        self._gi, self._gj = truth_cells_in_map(raster, T_raster_global, resolution_m)
        # Which raster cells lie in the mirror and the mirror cell of each, for its window.
        self._window: tuple[int, int, int, int] | None = None
        self._raster_inside = np.zeros(0, dtype=np.int64)
        self._grid_cell = np.zeros(0, dtype=np.int64)

    def on_raster(self) -> np.ndarray:
        """The mirrored map's classes at every raster cell (UNKNOWN outside the map)."""
        g = self.grid
        h, w = g.shape
        out = np.full(self._gi.shape, UNKNOWN, dtype=np.uint8)
        if not (h and w):
            return out
        if self._window != (g.i0, g.j0, h, w):  # the mirror grew: new gather indices
            rr, cc = g.to_index(self._gi, self._gj)
            inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            self._raster_inside = np.flatnonzero(inside)
            self._grid_cell = (rr * w + cc).ravel()[self._raster_inside]
            self._window = (g.i0, g.j0, h, w)
        out.ravel()[self._raster_inside] = classify(
            g["value"].ravel()[self._grid_cell], g["known"].ravel()[self._grid_cell]
        )
        return out


class Monitor(MapMirror):
    """Global map mirror plus its score against the truth, one timeline row per update."""

    def __init__(
        self, resolution_m: float, truth: TruthRaster, reachable: np.ndarray, T_world_global: Pose2
    ):
        super().__init__(resolution_m, truth, T_world_global)
        self.scorer = Scorer(truth, reachable)
        self.rows: list[dict] = []
        self.last_classes = np.zeros(0, dtype=np.uint8)  # on_raster() of the last record()

    def record(self, time_s: float, tick_s: float) -> dict:
        """One timeline row: map quality, fleet bytes, and per robot its bytes up and the age
        [s] of the newest map data the merger holds of it (empty before any)."""
        stats = self.last_stats
        self.last_classes = self.on_raster()
        quality = self.scorer.score_on_truth(self.last_classes)
        row = {
            "t_s": round(time_s, 3),
            **{k: round(v, 5) for k, v in quality.items()},
            **self.fleet(),
        }
        for r, v in sorted(stats.items()):
            row[f"up:{r}"] = int(v[0])
            row[f"age:{r}"] = round(time_s - v[3] * tick_s, 3) if v[3] >= 0 else None
        self.rows.append(row)
        return row

    def time_to(self, level: float) -> float | None:
        """First sim time whose coverage reached level, or None."""
        for row in self.rows:
            if row["coverage"] >= level:
                return row["t_s"]
        return None
