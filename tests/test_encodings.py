"""Every map encoding round-trips exactly and rebuilds the robot's grid in the merger's layer."""

import numpy as np
import pytest

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.gridmap.cells import HIMM, LOGODDS_MODEL
from fleetmap.gridmap.delta import CellPatch, apply_patch, layer_grid
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.merger import Merger
from fleetmap.sim.carmen import mapping_ranges, read_carmen
from fleetmap.transport.codec import DecodeError
from fleetmap.transport.encodings import ENCODINGS, encoding
from fleetmap.transport.messages import Ack, Delta, ForwardedScan, Scan


def intel_scans(data_dir, n):
    return read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz").scans[:n]


def run_agent(data_dir, name, model=LOGODDS_MODEL, n=150):
    """An agent fed real Intel-lab scans (8 m cap, no-returns clearing 2 m) with their
    corrected poses as odometry, publishing every 0.5 s; returns the agent and every delta
    payload it sent."""
    agent = Agent(
        "r0", AgentConfig(publish_period_s=0.5, scan_matching=False), 0.1, model, encoding(name)
    )
    payloads = []
    for k, s in enumerate(intel_scans(data_dir, n)):
        ranges = mapping_ranges(s.ranges_m, 8.0, 81.83)
        scan = Scan(
            "r0", k, ranges, -np.pi / 2, np.pi / (ranges.size - 1), 8.0, s.pose, no_return_m=2.0
        )
        payloads += publish(agent, k, scan, s.pose)
    for k in range(n, n + 50):  # no more scans: what is still dirty goes out
        payloads += publish(agent, k, None, s.pose)
    return agent, payloads


def publish(agent, k, scan, pose):
    """One tick; every delta is acknowledged at once, as the merger does on the next tick.
    Returns the payloads of deltas or forwarded scans."""
    out, _ = agent.step(k, scan, pose)
    for ch, m in out:
        if ch == "delta":
            agent.on_ack(Ack("r0", k, np.array([m.seq], dtype=np.int64)))
    return [m.encode() for ch, m in out if ch in ("delta", "fscan")]


@pytest.mark.parametrize("name", list(ENCODINGS))  # scan: the merger integrates the scans
def test_each_encoding_rebuilds_the_robots_grid_exactly(data_dir, name):
    agent, payloads = run_agent(data_dir, name)
    scans = name == "scan"
    merger = Merger(["r0"], MergerConfig(), 0.1, {"r0": (0.0, 0.0, 0.0)}, scans=scans)
    for p in payloads:
        if scans:
            merger.on_fscan(ForwardedScan.decode(p))
        else:
            d = Delta.decode(p)
            assert d.encoding == name
            merger.on_delta(d)
    g, layer = agent.grid, merger.layers["r0"]
    i0, j0, i1, j1 = g.bounds
    layer.ensure(i0, j0, i1 - 1, j1 - 1)
    r, c = j0 - layer.j0, i0 - layer.i0
    h, w = g.shape
    for ch in ("value", "known"):
        np.testing.assert_array_equal(layer[ch][r : r + h, c : c + w], g[ch], err_msg=ch)


@pytest.mark.slow
def test_encodings_differ_in_bytes_as_designed(data_dir):
    sizes = {
        name: sum(len(p) for p in run_agent(data_dir, name)[1])
        for name in ENCODINGS
        if name != "scan"
    }
    # full resends every known cell every period, patch the box of what changed, sparse only
    # the changed cells; compression only shrinks
    assert sizes["full"] > sizes["patch"] > sizes["sparse"] > sizes["sparse-z"]
    assert sizes["full-z"] < sizes["full"]


def test_dense_patches_carry_counting_misses_and_himm_values(data_dir):
    for model in (HIMM,):
        agent, payloads = run_agent(data_dir, "patch", model, n=60)
        layer = layer_grid(agent.grid.spec, model.has_misses)
        for k, p in enumerate(payloads):
            d = Delta.decode(p)
            apply_patch(
                layer,
                CellPatch(d.i_min, d.j_min, d.width, d.height, d.index, d.value, d.known, d.misses),
                k,
            )
        assert int(layer["value"].max()) == int(agent.grid["value"].max()) <= 15


def test_a_bad_encoding_or_a_box_that_does_not_fill_is_named():
    idx = np.arange(6)

    def delta(width, height, name):
        return Delta(
            "r0",
            0,
            0,
            (0.0, 0.0, 0.0),
            0,
            0,
            width,
            height,
            idx,
            np.zeros(6, np.int16),
            np.ones(6, bool),
            encoding=name,
        )

    assert Delta.decode(delta(3, 2, "patch").encode()).index.tolist() == idx.tolist()
    with pytest.raises(DecodeError) as e:  # 6 cells cannot fill a dense 3 x 3 box
        Delta.decode(delta(3, 3, "patch").encode())
    assert e.value.reason == "cell_count"
    unknown = delta(3, 3, "sparse-z").encode().replace(b"sparse-z", b"sparse-q")
    with pytest.raises(DecodeError) as e:
        Delta.decode(unknown)
    assert e.value.reason == "encoding"
    with pytest.raises(ValueError, match="unknown encoding"):
        encoding("png")


def test_forwarded_scans_round_trip_and_bad_ones_are_named():
    mm, pose = ForwardedScan.quantize(
        np.array([0.5, np.nan, -1.0, 12.3456, 70.0, np.inf]), (1.23456789, -2.0, 0.1)
    )
    assert mm.tolist() == [500, 0, 0, 12346, 65534, 65535]
    assert pose[0] == float(np.float32(1.23456789))
    fs = ForwardedScan("r1", 7, pose, mm, -1.0, 0.5, 10.0, no_return_m=3.0)
    back = ForwardedScan.decode(fs.encode())
    assert back.pose == pose and back.ranges_mm.tolist() == mm.tolist() and back.tick == 7
    assert np.isnan(back.ranges_m()[1]) and back.ranges_m()[3] == pytest.approx(12.346)
    assert np.isinf(back.ranges_m()[5]) and back.no_return_m == 3.0
    with pytest.raises(DecodeError) as e:
        ForwardedScan.decode(fs.encode().replace(b"\xa2nr\xcb@\x08", b"\xa2nr\xcb\xc0\x08"))
    assert e.value.reason == "out_of_range"  # a negative no-return length
    broken = fs.encode().replace(b"rmax", b"rmaz")
    with pytest.raises(DecodeError) as e:
        ForwardedScan.decode(broken)
    assert e.value.reason == "missing_field"


def test_a_delta_far_ahead_of_its_robots_newest_seq_is_refused():
    """One forged delta with seq 2^40 would outrank every later delta cell by cell."""
    from fleetmap.merger.merger import MAX_SEQ_AHEAD, SeqAheadError
    from fleetmap.transport.fuzzing import sample_delta

    merger = Merger(["r1"], MergerConfig(), 0.1, {"r1": (0.0, 0.0, 0.0)})
    merger.on_delta(sample_delta(seq=0))
    with pytest.raises(SeqAheadError):
        merger.on_delta(sample_delta(seq=2**40, value=np.full(4, 100, np.int8)))
    assert merger.newest_seq["r1"] == 0
    merger.on_delta(sample_delta(seq=MAX_SEQ_AHEAD))  # far, but within the bound
    layer = merger.layers["r1"]
    assert int(layer["seq"].max()) == MAX_SEQ_AHEAD
    assert int(layer["value"].max()) == 112  # the sample's own values, not the forged 100s
