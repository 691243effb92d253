"""A merger restart (run.faults "merger@T", the whole runs in test_faults.py): layers rebuilt
from the agents' snapshots equal the robots' grids bit for bit, later deltas go on from them,
bad snapshot replies are refused by reason, and the two processes' counts add up."""

import numpy as np
import pytest

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.merger import Merger
from fleetmap.merger.node import _STATE_FACTS
from fleetmap.sim.carmen import read_carmen
from fleetmap.sim.log_player import LogPlayer, carmen_laser_log
from fleetmap.transport.accounting import add_facts
from fleetmap.transport.codec import DecodeError
from fleetmap.transport.messages import Ack, Delta, Scan, SnapshotChunk, Status, TickMarker

CAP_M = 20.0
ROBOTS = ["r0", "r1"]


@pytest.fixture(scope="module")
def intel(data_dir):
    return read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")


def _merger() -> Merger:
    return Merger(ROBOTS, MergerConfig(), 0.1, {r: (0.0, 0.0, 0.0) for r in ROBOTS})


def _step(agents: dict, player: LogPlayer, k: int, mergers: list[Merger]) -> None:
    """Tick k of every agent on the Intel log; its deltas go to every merger, which ack them."""
    angles = player.angles
    for idx, (r, agent) in enumerate(agents.items()):
        ranges, odo = player.at(idx, k)
        scan = Scan(r, k, ranges, float(angles[0]), float(angles[1] - angles[0]), CAP_M, odo, 0.0)
        out, _ = agent.step(k, scan, odo)
        for channel, msg in out:
            if channel == "delta":
                for m in mergers:
                    m.on_delta(Delta.decode(msg.encode()))
        acked = mergers[0].pending_acks[r]
        agent.on_ack(Ack(r, k, np.array(acked, dtype=np.int64)))
        for m in mergers:
            m.pending_acks[r] = []


def _snapshot_through_the_wire(agent: Agent, k: int, chunk_cells: int) -> list[SnapshotChunk]:
    marker = TickMarker(agent.robot_id, k, 40, 0)
    status = Status(agent.robot_id, k, agent.state, agent.goal.goal_id)
    chunks = agent.snapshot(k, chunk_cells)
    return [
        SnapshotChunk.decode(SnapshotChunk(marker, 7, status, n, len(chunks), d).encode())
        for n, d in enumerate(chunks)
    ]


def _differing(agent: Agent, layer) -> np.ndarray:
    """(H, W) mask of the window of the agent's map, as what it sends makes it, where the
    layer's value or known flag differs."""
    g = agent.published_map()
    i0, j0, i1, j1 = g.bounds
    layer.ensure(i0, j0, i1 - 1, j1 - 1)
    r, c = j0 - layer.j0, i0 - layer.i0
    h, w = g.shape
    return (layer["value"][r : r + h, c : c + w] != g["value"]) | (
        (layer["known"][r : r + h, c : c + w] > 0) != (g["known"] > 0)
    )


@pytest.mark.slow
@pytest.mark.parametrize("send_submaps", [False, True], ids=["map", "submaps"])
def test_layers_rebuilt_from_snapshots_equal_the_grids_and_later_deltas_apply(intel, send_submaps):
    player = LogPlayer(carmen_laser_log(intel, 2, "corrected"), CAP_M)
    # No cap on a delta: the check below wants everything out at one publish tick.
    config = AgentConfig(max_delta_cells=10**6, send_submaps=send_submaps)
    agents = {r: Agent(r, config, 0.1) for r in ROBOTS}
    first = _merger()  # the merger that crashes: it had every delta
    for k in range(120):
        _step(agents, player, k, [first])
    rebuilt = _merger()
    for r, agent in agents.items():
        seq_before = agent.next_seq
        chunks = _snapshot_through_the_wire(agent, 119, chunk_cells=5000)
        assert len(chunks) >= 3  # chunked, whole rows each, one new seq for all
        assert {c.delta.seq for c in chunks} == {seq_before} and agent.next_seq == seq_before + 1
        # Every submap the robot has (or its map: -1), each in whole rows, and the submaps'
        # poses with the first.
        submaps = sorted({c.delta.submap for c in chunks})
        if send_submaps:
            assert submaps == list(range(len(agent.slam.submaps))) and len(submaps) >= 2
            assert chunks[0].delta.submap_poses.shape == (len(submaps), 3)
        else:
            assert submaps == [-1] and chunks[0].delta.submap_poses is None
        for k in submaps:
            rows = [
                set(np.divmod(c.delta.index, c.delta.width)[0] + c.delta.j_min)
                for c in chunks
                if c.delta.submap == k
            ]
            assert all(not (a & b) for n, a in enumerate(rows) for b in rows[n + 1 :])
        assert all(c.delta.index.size <= 5000 for c in chunks)
        for c in chunks:
            rebuilt.on_delta(c.delta, ack=False)
        rebuilt.resume_robot(chunks[0].status)
        assert not rebuilt.pending_acks[r]  # no robot waits for a snapshot's ack
        assert (
            int(np.count_nonzero(rebuilt.layers[r]["known"]))
            == int(np.count_nonzero(agent.published_map()["known"]))
            > 20000
        )
        assert not _differing(agent, rebuilt.layers[r]).any()  # bit for bit
    for k in range(120, 181):  # the crashed one's deltas no longer arrive; both get the new
        _step(agents, player, k, [rebuilt, first])
    for agent in agents.values():  # 180 is a publish tick: everything went out
        assert agent.pending_cells == 0
        assert not _differing(agent, rebuilt.layers[agent.robot_id]).any()
        assert not _differing(agent, first.layers[agent.robot_id]).any()


def test_an_empty_grid_gives_one_empty_chunk():
    agent = Agent("r0", AgentConfig(), 0.1)
    (chunk,) = _snapshot_through_the_wire(agent, 0, 100)
    assert chunk.delta.index.size == 0 and chunk.chunks == 1
    m = _merger()
    m.on_delta(chunk.delta, ack=False)
    assert not m.layers["r0"]["known"].any()


def test_bad_snapshot_replies_are_refused_by_reason():
    agent = Agent("r0", AgentConfig(), 0.1)
    (d,) = agent.snapshot(3)
    marker, status = TickMarker("r0", 3, 5, 0), Status("r0", 3, "idle", -1)
    good = SnapshotChunk(marker, 2, status, 0, 1, d)
    back = SnapshotChunk.decode(good.encode())
    assert (back.marker, back.received, back.status, back.chunk, back.chunks) == (
        marker,
        2,
        status,
        0,
        1,
    )
    assert back.delta.seq == d.seq and back.delta.index.size == 0
    bad = {
        "out_of_range": SnapshotChunk(marker, 2, status, 1, 1, d),  # chunk 1 of 1
        "wrong_robot": SnapshotChunk(
            TickMarker("r1", 3, 5, 0), 2, Status("r1", 3, "idle", -1), 0, 1, d
        ),
    }
    for reason, chunk in bad.items():
        with pytest.raises(DecodeError) as e:
            SnapshotChunk.decode(chunk.encode())
        assert e.value.reason == reason
    with pytest.raises(DecodeError):
        SnapshotChunk.decode(good.encode()[:-3])  # cut short


def test_the_facts_of_a_crashed_merger_add_to_its_restarted_self():
    before = {
        "bytes_sent": {"r0": 10, "r1": 5},
        "cells_applied": 100,
        "merges": [1],
        "robots_lost": {"r1": 50},
        "first_merge_s": {"r0": 3.0},
        "overlap_ratio": 0.1,
        "downlink": {"r0": {"max_second_bytes": 9.0, "bytes_by_second": {"1": 4.0}}},
    }
    after = {
        "bytes_sent": {"r0": 1},
        "cells_applied": 7,
        "merges": [2],
        "robots_lost": {"r1": 90},
        "first_merge_s": {"r0": 8.0, "r1": 9.0},
        "overlap_ratio": 0.3,
        "downlink": {"r0": {"max_second_bytes": 2.0, "bytes_by_second": {"1": 1.0, "2": 2.0}}},
    }
    assert add_facts(before, after, ("overlap_ratio",)) == {
        "bytes_sent": {"r0": 11, "r1": 5},
        "cells_applied": 107,
        "merges": [1, 2],
        "robots_lost": {"r1": 50},
        "first_merge_s": {"r0": 3.0, "r1": 9.0},
        "overlap_ratio": 0.3,
        "downlink": {"r0": {"max_second_bytes": 9.0, "bytes_by_second": {"1": 5.0, "2": 2.0}}},
    }


def test_a_restarted_mergers_alignments_are_its_own():
    """Poses are state, not counts: the restarted merger's replace the crashed one's."""
    before = {
        "start_alignments": {"r0": [0.0, 0.0, 0.0], "r1": [1.0, 2.0, 0.1]},
        "cluster_start_alignments": {"r0": {"r0": [0.0, 0.0, 0.0], "r1": [1.0, 2.0, 0.1]}},
        "clusters": [["r0", "r1"]],
    }
    after = {
        "start_alignments": {"r0": [0.0, 0.0, 0.0], "r1": [1.1, 2.0, 0.1]},
        "cluster_start_alignments": {
            "r0": {"r0": [0.0, 0.0, 0.0], "r1": [1.1, 2.0, 0.1]},
            "r2": {"r2": [0.0, 0.0, 0.0]},
        },
        "clusters": [["r0", "r1"], ["r2"]],
    }
    assert add_facts(before, after, _STATE_FACTS) == after
