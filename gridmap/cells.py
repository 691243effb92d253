"""Cell models: the log-odds model (the default: storage units, update constants, clamps and the
one classify rule) and the others a study can compare it with (HIMM, hit/miss counting)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNKNOWN = 0
FREE = 1
OCCUPIED = 2


@dataclass(frozen=True)
class LogOddsModel:
    """Log-odds in int16 storage, 1 unit = 1/32 log-odds (docs/concepts.md: Cells).

    The clamps fit int8, so int8 on the wire is lossless.
    """

    l_occ: int = 27  # +0.85 log-odds, p = 0.70 (OctoMap)
    l_free: int = -13  # -0.40 log-odds, p = 0.40
    lo_min: int = -64  # -2.0 log-odds, p = 0.12
    lo_max: int = 112  # +3.5 log-odds, p = 0.97
    occupied_at: int = 20  # >= +20 units (p >= 0.65) classifies occupied
    free_at: int = -13  # <= -13 units (one pass, p <= 0.40) classifies free

    @property
    def units_per_logodds(self) -> float:
        return 32.0


LOGODDS = LogOddsModel()


def classify(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Classify cells into UNKNOWN / FREE / OCCUPIED by the log-odds rule (LOGODDS_MODEL).

    Parameters
    ----------
    values : (H, W) integer array of log-odds units (any integer dtype; sums are clamped here).
    known : (H, W) bool or uint8, True where the cell was ever observed.

    Returns
    -------
    (H, W) uint8 of UNKNOWN (0), FREE (1), OCCUPIED (2).
    """
    return LOGODDS_MODEL.classify(values, known)


@dataclass(frozen=True)
class CellModel:
    """What a cell holds, how a scan updates it, how robots' cells fuse and how it classifies.

    Every model stores an int16 "value" channel per cell (log-odds units, HIMM certainty, or
    hits); counting also stores "misses". A scan changes each cell at most once (a hit wins over
    a pass): value += hit_value, misses += hit_misses on a hit, value += pass_value,
    misses += pass_misses on a pass, clamped to lo..hi. Fusion adds robots' channels (int32)
    and clamps to lo..hi when read: log-odds add, HIMM certainties add, counts add.
    On the wire value is int8 when lo..hi fits it (lossless), else int16.
    """

    name: str
    hit_value: int
    pass_value: int
    lo: int
    hi: int
    hit_misses: int = 0
    pass_misses: int = 0
    occupied_at: int = 0  # single-channel models: value >= occupied_at is occupied
    free_at: int = 0  # ... value <= free_at is free (when known)

    @property
    def has_misses(self) -> bool:
        return self.hit_misses != 0 or self.pass_misses != 0

    @property
    def wire_dtype(self) -> np.dtype:
        return np.dtype(np.int8) if -128 <= self.lo and self.hi <= 127 else np.dtype(np.int16)

    @property
    def wire_value_type(self) -> str:
        """How a delta carries the model's values: "i1" (int8) when they fit, else "i2"."""
        return "i1" if self.wire_dtype.itemsize == 1 else "i2"

    def clamp(self, values: np.ndarray) -> np.ndarray:
        return np.clip(values, self.lo, self.hi).astype(np.int16)

    def classify(
        self, values: np.ndarray, known: np.ndarray, misses: np.ndarray | None = None
    ) -> np.ndarray:
        """(H, W) uint8 UNKNOWN / FREE / OCCUPIED from (fused) channels; sums are clamped."""
        out = np.zeros(np.shape(values), dtype=np.uint8)
        if self.has_misses:  # counting: occupied at hits / (hits + misses) >= 0.5, n >= 2
            if misses is None:
                raise ValueError(f"the {self.name} model needs the misses channel")
            v = np.clip(values, self.lo, self.hi)
            k = known.astype(bool)
            hits = v.astype(np.int32)
            n = hits + np.clip(misses, self.lo, self.hi)
            out[k & (n >= 1) & (2 * hits < n)] = FREE
            out[k & (n >= 2) & (2 * hits >= n)] = OCCUPIED
            return out
        from fleetmap.gridmap.classify_kernel import classify_single  # numba: loaded on use

        classify_single(
            np.ravel(values),
            np.ravel(known),
            self.lo,
            self.hi,
            self.free_at,
            self.occupied_at,
            out.ravel(),
        )
        return out

    def classify_grid(self, grid, box: tuple[slice, slice] = np.s_[:, :]) -> np.ndarray:
        """Classes of a Grid holding this model's channels ("value", "known", ["misses"]), or
        of the array box (a pair of slices) of it."""
        misses = grid.arrays.get("misses")
        return self.classify(
            grid["value"][box], grid["known"][box], None if misses is None else misses[box]
        )

    def display(
        self, values: np.ndarray, known: np.ndarray, misses: np.ndarray | None = None
    ) -> np.ndarray:
        """int8 log-odds units that classify (log-odds rule) as this model classifies: what the
        map stream, map.npz and the exports carry. For log-odds this is the clamped value."""
        if self is LOGODDS_MODEL:
            return self.clamp(values).astype(np.int8)
        classes = self.classify(values, known, misses)
        out = np.zeros(classes.shape, dtype=np.int8)
        out[classes == FREE] = LOGODDS.lo_min
        out[classes == OCCUPIED] = LOGODDS.lo_max
        return out


LOGODDS_MODEL = CellModel(
    "logodds",
    LOGODDS.l_occ,
    LOGODDS.l_free,
    LOGODDS.lo_min,
    LOGODDS.lo_max,
    occupied_at=LOGODDS.occupied_at,
    free_at=LOGODDS.free_at,
)
# Borenstein & Koren's histogramic in-motion mapping: +3 on a hit, -1 on a pass, 0..15.
# Occupied from one clean hit (3); free when passes outweigh hits (a cell passed stays at 0).
HIMM = CellModel("himm", 3, -1, 0, 15, occupied_at=3, free_at=1)
# Reflection maps: hits and misses counted; occupied at hits / (hits + misses) >= 0.5 with at
# least 2 observations (docs/concepts.md: Cells), free below 0.5.
COUNTING = CellModel("counting", 1, 0, 0, 32767, hit_misses=0, pass_misses=1)
CELL_MODELS = {m.name: m for m in (LOGODDS_MODEL, HIMM, COUNTING)}


def cell_model(name: str) -> CellModel:
    if name not in CELL_MODELS:
        raise ValueError(f"unknown cell model {name!r} (known: {', '.join(CELL_MODELS)})")
    return CELL_MODELS[name]
