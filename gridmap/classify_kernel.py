"""The single-channel classify kernel of gridmap.cells, in a module of its own so that reading a
configuration (which names cell models) does not load numba."""

from numba import njit

from fleetmap.gridmap.cells import FREE, OCCUPIED


@njit(cache=True)
def classify_single(values, known, lo, hi, free_at, occupied_at, out):
    """One pass of the single-channel rule (the value clamped to lo..hi, then compared): the
    planners classify whole maps every second, and numpy's masks took 4 passes."""
    for k in range(values.size):
        if not known[k]:
            continue
        v = min(max(values[k], lo), hi)
        if v >= occupied_at:
            out[k] = OCCUPIED
        elif v <= free_at:
            out[k] = FREE
