"""The log-odds cell model: storage units, update constants, clamps and the one classify rule."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNKNOWN = 0
FREE = 1
OCCUPIED = 2


@dataclass(frozen=True)
class LogOddsModel:
    """Log-odds in int16 storage, 1 unit = 1/32 log-odds (DESIGN.md: Cells).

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


def classify(values: np.ndarray, known: np.ndarray, model: LogOddsModel = LOGODDS) -> np.ndarray:
    """Classify cells into UNKNOWN / FREE / OCCUPIED.

    Parameters
    ----------
    values : (H, W) integer array of log-odds units (any integer dtype; sums are clamped here).
    known : (H, W) bool or uint8, True where the cell was ever observed.

    Returns
    -------
    (H, W) uint8 of UNKNOWN (0), FREE (1), OCCUPIED (2).
    """
    v = np.clip(values, model.lo_min, model.lo_max)
    k = known.astype(bool)
    out = np.zeros(v.shape, dtype=np.uint8)
    out[k & (v <= model.free_at)] = FREE
    out[k & (v >= model.occupied_at)] = OCCUPIED
    return out
