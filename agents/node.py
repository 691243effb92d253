"""The agent node: one robot's core in a Zenoh session, stepping on the sim's clock."""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.gridmap.cells import cell_model
from fleetmap.gridmap.delta import CellPatch
from fleetmap.gridmap.mapio import save_cells, write_ros_map
from fleetmap.gridmap.pose_graph import load_optimiser
from fleetmap.gridmap.transform import Pose2
from fleetmap.gridmap.warmup import warm_kernels
from fleetmap.transport.accounting import BadMessages, add_facts
from fleetmap.transport.bus import Bus
from fleetmap.transport.codec import DecodeError
from fleetmap.transport.encodings import encoding
from fleetmap.transport.keys import ROBOT_HEARS, ROBOT_SENDS, Keys
from fleetmap.transport.link import PERFECT_LINK, UP, Budget, LinkConfig, LinkSender
from fleetmap.transport.messages import (
    Ack,
    Clock,
    Entry,
    EntryAsk,
    Goal,
    LinkState,
    ResumeChunk,
    Scan,
    SnapshotChunk,
    Status,
    TickMarker,
)
from fleetmap.transport.network import OPEN, NetworkSettings
from fleetmap.transport.runtime import NodeRuntime
from fleetmap.transport.settings import RunSettings, crash_tick

log = logging.getLogger(__name__)

# What an agent sends (the merger's channels, and its command to the sim): their subscribers
# must be known to its session before it reports ready.
SENT_CHANNELS = ("delta", "pose", "status", "tick", "cmd")
assert set(SENT_CHANNELS) <= set(ROBOT_SENDS)  # what the router lets it put


def run_agent(
    run: RunSettings,
    config: AgentConfig,
    robot_id: str,
    tick_s: float,
    scan_every_ticks: int,
    link: LinkConfig = PERFECT_LINK,
    network: NetworkSettings = OPEN,
    resume: bool = False,
) -> int:
    """Run one robot until the sim ends the run (or disappears). resume: its agent crashed
    earlier in the run, and this one takes the robot up from the merger's copy of its map and
    its last pose (as run.faults ROBOT@T+DOWN asks, or a robot restarted by hand); a robot that
    run.joins plans enters at its time."""
    if robot_id not in run.robots:
        raise ValueError(f"robot {robot_id!r} is not one of the run's robots {run.robots}")
    warm_kernels()  # before it reports ready, not in its first ticks
    if config.closes_loops:
        load_optimiser()
    keys = Keys(run.run_id)
    agent = Agent(
        robot_id,
        config,
        tick_s,
        cell_model(run.cell_model),
        encoding(run.encoding),
        link,
        rank=run.robots.index(robot_id),
        return_home=run.return_home,
    )
    uplink = LinkSender.for_robot(link, tick_s, run.seed, run.robots.index(robot_id), UP)
    node = NodeRuntime(Bus(keys, robot_id, run.hub, network=network), BadMessages(robot_id))
    try:
        record = Path(run.out_dir) / "deltas" if config.record_deltas else None
        if record is not None:
            record.mkdir(parents=True, exist_ok=True)
        crash_at = run.crash_times().get(robot_id)
        crash_k = None if crash_at is None else crash_tick(crash_at, tick_s)
        loop = _AgentLoop(node, keys, agent, uplink, scan_every_ticks, record, crash_k)
        if resume or robot_id in run.join_times():
            loop.enter_at(_enter(node.bus, keys, agent, adopt_map=True))
        crashed = loop.run()
        _write_outputs(Path(run.out_dir), agent, uplink, node.bus, node.bad, loop.pending, resume)
        if crashed and crash_k is not None:
            if robot_id in run.return_times():
                _keep_as_crashed(Path(run.out_dir), robot_id)
            _crash(robot_id, crash_k)
    finally:
        node.close()
    return 0


def _crash(robot_id: str, k: int) -> None:
    """Die as a crashed process does: no goodbye on the wire, the session torn down by the OS,
    so the others see the liveliness token go. The counts and maps were written just before,
    so the run's outputs stay whole."""
    log.warning("agent %s: crashing at tick %d, as run.faults asks", robot_id, k)
    logging.shutdown()
    os.kill(os.getpid(), signal.SIGKILL)


class _AgentLoop:
    """One robot stepping on the sim's clock: its handlers hold the clocks, scans and link
    states by tick, and count the merger's messages; run() steps each tick whose inputs are in.

    Parameters
    ----------
    node : the robot's node runtime.
    keys : the run's keys.
    agent : the robot core.
    uplink : its link to the merger.
    scan_every : ticks between scans.
    record : folder every delta payload is written to (agent.record_deltas), or None.
    crash_k : the tick run.faults crashes it at, or None.
    """

    def __init__(
        self,
        node: NodeRuntime,
        keys: Keys,
        agent: Agent,
        uplink: LinkSender,
        scan_every: int,
        record: Path | None,
        crash_k: int | None,
    ):
        self.node, self.bus, self.keys, self.agent = node, node.bus, keys, agent
        self.uplink, self.scan_every, self.record, self.crash_k = (
            uplink,
            scan_every,
            record,
            crash_k,
        )
        self.clocks: dict[int, Clock] = {}
        self.scans: dict[int, Scan] = {}
        self.links: dict[int, LinkState] | None = {} if uplink.config.has_reachability else None
        self.received = 0  # merger -> this robot messages
        self.sent = 0  # this robot -> merger fleet messages
        # What the last tick marker reported (acks arriving after it, in any order, do not
        # change the outputs).
        self.pending = 0
        self.odom: Pose2 = (0.0, 0.0, 0.0)
        self.k = 0
        self.ended = False
        rid = agent.robot_id
        node.on_message(keys.clock, Clock.decode, self.on_clock)
        node.on_message(keys.robot(rid, "scan"), Scan.decode, self.on_scan)
        node.on_message(keys.robot(rid, "link"), LinkState.decode, self.on_link)
        # Counted before they are decoded, so a malformed one never holds the tick.
        node.on_message(keys.robot(rid, "goal"), bytes, self.on_goal)
        node.on_message(keys.robot(rid, "ack"), bytes, self.on_ack)
        assert set(ROBOT_HEARS) == {"scan", "link", "goal", "ack"}
        node.on_query(keys.robot(rid, "snapshot"), self.on_snapshot_query)
        node.on_nodes(lambda _id: None, self.on_left)
        node.ready([keys.robot(rid, c) for c in SENT_CHANNELS])

    def enter_at(self, place: _Place) -> None:
        """Take the run up at place (after tick 0), forgetting what was held before it."""
        self.k, self.sent, self.received = place.tick, place.sent, place.received
        _forget_before(self.k, self.clocks, self.scans, self.links)

    # --- handlers ------------------------------------------------------------------------
    def on_clock(self, clock: Clock, _key: str) -> None:
        if clock.end:
            self.ended = True
        elif clock.tick > self.k:
            # In lock step the sim ticks on only once this robot's command of tick k is in: a
            # later clock means the run went on without it.
            log.warning(
                "agent %s: the run is at tick %d, past %d", self.agent.robot_id, clock.tick, self.k
            )
            self.enter_at(_enter(self.bus, self.keys, self.agent, adopt_map=False))
            self.agent.reenter()
        elif clock.tick == self.k:
            self.clocks[clock.tick] = clock

    def on_scan(self, scan: Scan, _key: str) -> None:
        self.scans[scan.tick] = scan
        if scan.tick == self.k and self.k != self.crash_k:
            self.agent.match_ahead(scan)  # while the merger handles the last tick

    def on_link(self, state: LinkState, _key: str) -> None:
        if self.links is not None:
            self.links[state.tick] = state

    def on_goal(self, raw: bytes, _key: str) -> None:
        self.received += 1
        self.agent.on_goal(Goal.decode(raw))

    def on_ack(self, raw: bytes, _key: str) -> None:
        self.received += 1
        self.agent.on_ack(Ack.decode(raw))

    def on_snapshot_query(self, ev) -> None:
        # Between ticks, so the grid, the counts and the marker agree: tick k - 1 done.
        marker = TickMarker(self.agent.robot_id, self.k - 1, self.sent, self.pending)
        _answer_snapshot(self.bus, ev.query, self.agent, marker, self.received)

    def on_left(self, node_id: str) -> None:
        if node_id == "sim" and _sim_gone(self.bus):
            self.ended = True

    # --- ticks ---------------------------------------------------------------------------
    def run(self) -> bool:
        """Step on the sim's clock until the run ends (False), or until tick crash_k is in
        hand (then True, before the tick is done: the sim and the merger wait for it until
        the robot's liveliness token goes, so every run drops the robot at that same tick)."""
        while True:
            self.node.step()
            if self.ended:
                return False
            while self._tick_ready():
                if self.k == self.crash_k:
                    return True
                self._step()

    def _tick_ready(self) -> bool:
        """Tick k can run: its clock, its scan, its link state (with a range limit) and every
        message the merger announced are in hand."""
        k = self.k
        clock = self.clocks.get(k)
        if clock is None or self.received < clock.merger_sent.get(self.agent.robot_id, 0):
            return False
        if k % self.scan_every == 0 and k not in self.scans:
            return False
        return self.links is None or k in self.links

    def _step(self) -> None:
        k, agent, uplink, rid = self.k, self.agent, self.uplink, self.agent.robot_id
        clock = self.clocks.pop(k)
        if clock.drain and not agent.draining:
            agent.start_drain()
        if self.links is not None:
            state = self.links.pop(k)
            uplink.set_reachable(k, state.reachable)
            agent.on_link(state)
        scan = self.scans.pop(k, None)
        if scan is not None:
            self.odom = scan.odom
        budget = Budget.of(uplink, k) if uplink.config.constrained else None
        out, cmd = agent.step(k, scan, self.odom, budget)
        for channel, msg in out:
            payload = msg.encode()
            uplink.send(k, channel, payload)
            if self.record is not None and channel == "delta":
                (self.record / f"{rid}-{msg.seq:06d}.bin").write_bytes(payload)
        for channel, payload in uplink.due(k):
            self.bus.publish(self.keys.robot(rid, channel), payload, rid, channel)
            self.sent += 1
        self.bus.publish(self.keys.robot(rid, "cmd"), cmd.encode(), rid, "cmd")
        self.pending = agent.pending_cells
        marker = TickMarker(rid, k, self.sent, self.pending, agent.going_home)
        self.bus.publish(self.keys.robot(rid, "tick"), marker.encode(), rid, "tick")
        self.k += 1


@dataclass(frozen=True)
class _Place:
    """Where a robot enters the run: the tick, and the fleet messages it has sent to the
    merger and received from it, as the merger counts them."""

    tick: int
    sent: int
    received: int


ENTRY_TRIES = 5
ENTRY_TIMEOUT_S = 30.0  # per query


def _enter(bus: Bus, keys: Keys, agent: Agent, adopt_map: bool) -> _Place:
    """Enter the run after tick 0: ask the merger for its copy of the robot's map and its
    counts (adopt_map: the map and pose become the robot's), then the sim for the tick to
    enter at (and the odometry reading of that pose). RuntimeError if either never answers."""
    rid = agent.robot_id
    chunks = _ask(bus, keys.robot(rid, "resume"), None, ResumeChunk.decode, _whole_resume)
    head = chunks[0]
    ask = EntryAsk(rid, head.pose_tick if adopt_map else -1)
    (entry,) = _ask(bus, keys.robot(rid, "enter"), ask.encode(), Entry.decode, _one_entry)
    if adopt_map:
        patches = [
            CellPatch(
                c.delta.i_min,
                c.delta.j_min,
                c.delta.width,
                c.delta.height,
                c.delta.index,
                c.delta.value.astype(np.int16),
                c.delta.known,
                c.delta.misses,
            )
            for c in chunks
        ]
        pose = head.pose if head.pose_tick >= 0 else agent.pose
        agent.resume(patches, pose, entry.odom if head.pose_tick >= 0 else None, head.next_seq)
    log.info(
        "agent %s: enters at tick %d from %d cells of the merger's (pose of tick %d)",
        rid,
        entry.tick,
        sum(c.delta.index.size for c in chunks),
        head.pose_tick,
    )
    return _Place(entry.tick, head.received, head.sent)


def _ask(bus: Bus, key: str, payload: bytes | None, decode, whole) -> list:
    """The replies to a query on key, decoded, once whole(replies) says "" (else why not),
    asked up to ENTRY_TRIES times."""
    why = "no reply"
    for _ in range(ENTRY_TRIES):
        replies = []
        for raw in bus.query(key, ENTRY_TIMEOUT_S, payload):
            try:
                replies.append(decode(raw))
            except DecodeError as e:
                log.warning("%s: a bad reply: %s", key, e)
        why = whole(replies)
        if not why:
            return replies
        log.warning("%s: %s; asking again", key, why)
        time.sleep(1.0)
    raise RuntimeError(f"{key}: {why} after {ENTRY_TRIES} tries")


def _whole_resume(chunks: list[ResumeChunk]) -> str:
    if not chunks:
        return "no reply (is the merger running?)"
    chunks.sort(key=lambda c: c.chunk)
    head = chunks[0]
    if [c.chunk for c in chunks] != list(range(head.chunks)):
        return f"{len(chunks)} chunks of {head.chunks}"
    if any(
        (c.pose_tick, c.next_seq, c.sent) != (head.pose_tick, head.next_seq, head.sent)
        for c in chunks
    ):
        return "chunks of different replies"
    return ""


def _one_entry(entries: list[Entry]) -> str:
    return "" if len(entries) == 1 else f"{len(entries)} replies, not one (is the sim running?)"


SIM_GONE_GRACE_S = 10.0  # wall time the sim's token may take to come back


def _sim_gone(bus: Bus) -> bool:
    """Whether the sim is gone for good. Its token also goes when this node's own session was
    cut (a freeze longer than the lease): then it comes back once the session reconnects."""
    deadline = time.monotonic() + SIM_GONE_GRACE_S
    while time.monotonic() < deadline:
        if "sim" in bus.alive_nodes(timeout_s=1.0):
            return False
        time.sleep(0.2)
    return True


def _forget_before(k: int, *held: dict | None) -> None:
    """Drop what was held for ticks before k (a robot that entered again at k)."""
    for d in held:
        if d is not None:
            for t in [t for t in d if t < k]:
                del d[t]


def _answer_snapshot(bus: Bus, query, agent: Agent, marker: TickMarker, received: int) -> None:
    """Reply to a snapshot query with the whole grid in chunks; the replies are fleet bytes
    on the snapshot channel (they bypass the link model: a restart is a recovery path)."""
    rid = agent.robot_id
    chunks = agent.snapshot(marker.tick)
    status = Status(rid, marker.tick, agent.state, agent.goal.goal_id)
    payloads = [
        SnapshotChunk(marker, received, status, n, len(chunks), d).encode()
        for n, d in enumerate(chunks)
    ]
    bus.reply(query, payloads, rid, "snapshot")
    log.info(
        "agent %s: sent a snapshot after tick %d (%d cells in %d chunks, %d bytes)",
        rid,
        marker.tick,
        sum(d.index.size for d in chunks),
        len(chunks),
        sum(map(len, payloads)),
    )


def _write_outputs(
    out: Path,
    agent: Agent,
    uplink: LinkSender,
    bus: Bus,
    bad: BadMessages,
    pending_cells: int,
    resumed: bool = False,
) -> None:
    """The robot's map, cells, trajectory and facts. An agent that resumed after a crash adds
    its crashed self's counts and trajectory (nodes/<id>_crashed.json, ..._crashed.npy)."""
    (out / "robots").mkdir(parents=True, exist_ok=True)
    (out / "nodes").mkdir(parents=True, exist_ok=True)
    g = agent.grid
    res = g.spec.resolution_m
    write_ros_map(
        out / "robots" / f"{agent.robot_id}.yaml",
        agent.model.classify_grid(g),
        res,
        (g.i0 * res, g.j0 * res),
    )
    published = agent.published_map()  # what the merger's copy must equal
    facts = {
        "bytes_sent": bus.counter.fleet_bytes("up").get(agent.robot_id, 0),
        "messages_sent": bus.counter.fleet_messages("up").get(agent.robot_id, 0),
        "by_channel": bus.counter.by_channel(),
        "distance_m": agent.distance_m,
        "cells_updated": agent.cells_updated,
        "resumed_cells": agent.resumed_cells,
        "bad_messages": dict(bad.by_reason),
        "final_state": agent.state,
        "scans_matched": agent.scans_matched,
        "scans_recovered": agent.slam.scans_recovered,
        "loops_closed": agent.loops_closed,
        "loop_closure_ticks": list(agent.slam.loop_ticks),
        "map_rebuilds": agent.slam.map_rebuilds,
        "sends_submaps": agent.sends_submaps,
        "rebuild_cells": agent.rebuild_cells,
        "rebuild_bytes": agent.rebuild_bytes,
        "submap_pose_bytes": agent.publisher.pose_bytes,
        "pending_cells": pending_cells,
        "uplink": uplink.facts(),
        "cpu_s": time.process_time(),
    }
    save_cells(out / "robots" / f"{agent.robot_id}_cells.npz", {agent.robot_id: published})
    nodes, rid = out / "nodes", agent.robot_id
    trajectory = np.asarray(agent.trajectory).reshape(-1, 4)
    if resumed and (nodes / f"{rid}_crashed.json").exists():
        before = json.loads((nodes / f"{rid}_crashed.json").read_text())
        states = ("final_state", "pending_cells", "sends_submaps")
        facts = add_facts(before, facts, state_facts=states)
        earlier = np.load(nodes / f"{rid}_trajectory_crashed.npy").reshape(-1, 4)
        trajectory = np.concatenate([earlier, trajectory])
    np.save(nodes / f"{rid}_trajectory.npy", trajectory)
    np.save(nodes / f"{rid}_graph.npy", agent.slam.graph_trajectory())
    (nodes / f"{rid}.json").write_text(json.dumps(facts, indent=1))


def _keep_as_crashed(out: Path, robot_id: str) -> None:
    """A crashing agent's facts and trajectory, kept for the agent that resumes it."""
    nodes = out / "nodes"
    (nodes / f"{robot_id}.json").replace(nodes / f"{robot_id}_crashed.json")
    (nodes / f"{robot_id}_trajectory.npy").replace(nodes / f"{robot_id}_trajectory_crashed.npy")
