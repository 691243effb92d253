"""Deltas: extraction, exact rebuild in the merger's mirror despite duplicates and reordering,
and resending of unacknowledged cells."""

import numpy as np

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.gridmap.delta import CellPatch, apply_patch, extract_dirty, layer_grid
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.transport.messages import Ack, Delta, Scan


def _scans(seed, n):
    rng = np.random.default_rng(seed)
    angles = np.linspace(-np.pi, np.pi, 180, endpoint=False)
    for k in range(n):
        yield (k * 0.3, 0.2 * np.sin(k), 0.1 * k), rng.uniform(0.5, 6.0, 180), angles


def _mirror_matches(grid, layer):
    i0, j0, i1, j1 = grid.bounds
    layer.ensure(i0, j0, i1 - 1, j1 - 1)
    r, c = j0 - layer.j0, i0 - layer.i0
    h, w = grid.shape
    np.testing.assert_array_equal(layer["value"][r : r + h, c : c + w], grid["value"])
    np.testing.assert_array_equal(layer["known"][r : r + h, c : c + w], grid["known"])


def test_deltas_with_duplicates_and_reordering_rebuild_the_grid_exactly():
    spec = GridSpec(0.05)
    grid = robot_grid(spec)
    integ = ScanIntegrator()
    patches = []
    for pose, ranges, angles in _scans(1, 12):
        integ.integrate(grid, *pose, ranges, angles, 6.0)
        patches.append((len(patches), extract_dirty(grid, 10**6)))
    rng = np.random.default_rng(7)
    wire = patches + [patches[k] for k in rng.integers(0, len(patches), 8)]  # duplicates
    rng.shuffle(wire)  # and reordering
    layer = layer_grid(spec)
    for seq, p in wire:
        # through the wire format, as the merger sees it
        d = Delta.decode(
            Delta(
                "r0",
                seq,
                0,
                (0.0, 0.0, 0.0),
                p.i_min,
                p.j_min,
                p.width,
                p.height,
                p.index,
                p.value,
                p.known,
            ).encode()
        )
        apply_patch(
            layer, CellPatch(d.i_min, d.j_min, d.width, d.height, d.index, d.value, d.known), d.seq
        )
    _mirror_matches(grid, layer)


def test_older_seq_never_overwrites_newer():
    layer = layer_grid(GridSpec(0.05))
    new = CellPatch(0, 0, 2, 1, np.array([0, 1]), np.array([20, 30], np.int8), np.ones(2, bool))
    old = CellPatch(0, 0, 2, 1, np.array([0, 1]), np.array([-5, -6], np.int8), np.ones(2, bool))
    assert apply_patch(layer, new, 5) == 2
    assert apply_patch(layer, old, 4) == 0
    r, c = layer.to_index(np.array([0, 1]), np.array([0, 0]))
    assert layer["value"][r, c].tolist() == [20, 30]


def test_extract_respects_the_cap_and_leaves_the_rest_dirty():
    grid = robot_grid(GridSpec(0.05))
    ScanIntegrator().integrate(
        grid, 0, 0, 0, np.full(90, 3.0), np.linspace(-np.pi, np.pi, 90, endpoint=False), 5.0
    )
    total = int(grid["dirty"].sum())
    first = extract_dirty(grid, 100)
    assert first.n_cells == 100
    assert int(grid["dirty"].sum()) == total - 100
    assert np.all(np.diff(first.index) > 0)


def _scan(k):
    angles = np.linspace(-np.pi, np.pi, 90, endpoint=False).astype(np.float32)
    return Scan(
        "r0",
        k,
        np.full(90, 2.0 + 0.1 * k, np.float32),
        float(angles[0]),
        float(angles[1] - angles[0]),
        5.0,
        (0.0, 0.0, 0.0),
    )


def test_unacknowledged_cells_are_sent_again_and_acknowledged_ones_are_not():
    config = AgentConfig(publish_period_s=0.1, ack_timeout_s=0.2)
    agent = Agent("r0", config, tick_s=0.1)
    out, _ = agent.step(0, _scan(0), (0.0, 0.0, 0.0))
    first = next(m for ch, m in out if ch == "delta")
    agent.step(1, None, (0.0, 0.0, 0.0))  # nothing new, not yet timed out
    out, _ = agent.step(2, None, (0.0, 0.0, 0.0))
    resent = next(m for ch, m in out if ch == "delta")  # seq 0 timed out: its cells again
    assert resent.seq == 1 and resent.index.size == first.index.size
    agent.on_ack(Ack("r0", 2, np.array([1])))
    out, _ = agent.step(3, None, (0.0, 0.0, 0.0))
    assert not [m for ch, m in out if ch == "delta"]
    out, _ = agent.step(4, None, (0.0, 0.0, 0.0))
    assert not [m for ch, m in out if ch == "delta"]  # acked: never sent again
