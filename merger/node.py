"""The merger node: the merger core in a Zenoh session, stepping on the agents' tick markers."""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleetmap.gridmap.cells import cell_model
from fleetmap.gridmap.delta import whole_grid_patches
from fleetmap.gridmap.grid import nonzero_box
from fleetmap.gridmap.mapio import ros_occupancy, save_cells, save_npz
from fleetmap.gridmap.transform import Pose2
from fleetmap.gridmap.warmup import warm_kernels
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.merger import Merger, SeqAheadError
from fleetmap.merger.robot_maps import SubmapError
from fleetmap.transport.accounting import BadMessages, ByteCounter, add_facts
from fleetmap.transport.bus import Bus
from fleetmap.transport.codec import DecodeError
from fleetmap.transport.encodings import encoding
from fleetmap.transport.keys import FLEET_UP, MERGER_HEARS, Keys
from fleetmap.transport.link import DOWN, PERFECT_LINK, Budget, LinkConfig, LinkSender, Outbox
from fleetmap.transport.messages import (
    Clock,
    Control,
    Delta,
    Done,
    ForwardedScan,
    LinkState,
    PoseEstimate,
    ResumeChunk,
    SnapshotChunk,
    Status,
    TickMarker,
)
from fleetmap.transport.network import OPEN, NetworkSettings
from fleetmap.transport.ros2 import RobotView, Ros2Bridge
from fleetmap.transport.runtime import NodeRuntime
from fleetmap.transport.settings import MERGER, RunSettings, crash_tick

log = logging.getLogger(__name__)
SNAPSHOT_TIMEOUT_S = 30.0  # per query (a snapshot of a large map is a few MB)
SNAPSHOT_TRIES = 3
SNAPSHOT_CHUNK_CELLS = 100_000  # cells per resume reply (a few hundred kB at most)
_DECODE = {
    "delta": Delta.decode,
    "fscan": ForwardedScan.decode,
    "pose": PoseEstimate.decode,
    "status": Status.decode,
    "tick": TickMarker.decode,
    "link": LinkState.decode,
}
assert set(_DECODE) == set(MERGER_HEARS)


def known_alignments(run: RunSettings) -> dict[str, Pose2] | None:
    """T_global_r with known starts (the global frame is the world frame), else None."""
    if not run.known_starts:
        return None
    if len(run.starts) != len(run.robots):
        raise ValueError(f"{len(run.robots)} robots but {len(run.starts)} start poses")
    return {r: tuple(s) for r, s in zip(run.robots, run.starts, strict=True)}


def run_merger(
    run: RunSettings,
    config: MergerConfig,
    tick_s: float,
    link: LinkConfig = PERFECT_LINK,
    restart: bool = False,
    monitored: bool = False,
    network: NetworkSettings = OPEN,
) -> int:
    """Run the merger until the sim ends the run. run.faults may crash it at a tick ("merger@T");
    restart: it is the merger started again after that crash, and rebuilds every layer from the
    agents' snapshots before it handles that tick. monitored: a monitor follows the map stream
    (fleetmap run); the merger waits for its subscription before it reports ready, as the
    updates are changes since the last one and the monitor needs every one."""
    crash_at = run.merger_crash_time()
    if restart and crash_at is None:
        raise ValueError("a merger restart needs run.faults to say when the merger crashed")
    crash_k = None if crash_at is None else crash_tick(crash_at, tick_s)
    warm_kernels()  # before it reports ready, not in its first ticks
    keys = Keys(run.run_id)
    merger = Merger(
        list(run.robots),
        config,
        tick_s,
        known_alignments(run),
        cell_model(run.cell_model),
        scans=encoding(run.encoding).cells == "scans",
    )
    node = NodeRuntime(Bus(keys, MERGER, run.hub, network=network), BadMessages(MERGER))
    bus, bad = node.bus, node.bad
    out = Path(run.out_dir)
    loop = None
    try:
        gone = _gone_before(run, crash_k, tick_s) if restart else set()
        links = {
            r: LinkSender.for_robot(link, tick_s, run.seed, idx, DOWN)
            for idx, r in enumerate(run.robots)
        }
        inbound = ByteCounter()
        loop = _MergerLoop(node, keys, merger, run, inbound, links, gone)
        bus.wait_for_subscribers(
            [keys.robot(r, c) for r in run.robots if r not in gone for c in ("goal", "ack")]
            + [keys.done]
            + ([keys.map] if monitored else [])
        )
        resume = _rebuild(bus, keys, merger, run, crash_k, gone, bad, inbound) if restart else None
        if resume is not None:
            loop.resume_at(resume)
        node.ready()
        crashed = loop.run(None if restart else crash_k)
        if crashed:
            _write_outputs(out, merger, bus, bad, inbound, links, crash_k)
            _crash(crash_k)
        _write_outputs(out, merger, bus, bad, inbound, links, resume=resume)
        loop.publish_final()
    finally:
        if loop is not None:
            loop.close()
        node.close()
    return 0


def _crash(k: int) -> None:
    """Die as a crashed process does (no goodbye; the OS tears the session down). What it
    counted went to nodes/merger_crashed.json first, so the run's totals stay whole; its maps
    are not used: the merger started again rebuilds them from the agents."""
    log.warning("merger: crashing at tick %d, as run.faults asks", k)
    logging.shutdown()
    os.kill(os.getpid(), signal.SIGKILL)


@dataclass
class _Resume:
    """Where a restarted merger takes the tick protocol up: tick k, with every live robot's
    marker of k, the fleet messages each has sent (received here) and the merger's messages
    each has received (sent here); and what each snapshot held (cells, bytes)."""

    k: int
    markers: dict[str, TickMarker]
    received: dict[str, int]
    sent: dict[str, int]
    cells: dict[str, int]
    snapshot_bytes: dict[str, int]


def _gone_before(run: RunSettings, k: int, tick_s: float) -> set[str]:
    """Robots whose agent run.faults crashed by tick k (as that tick began, or before)."""
    return {r for r, t in run.crash_times().items() if crash_tick(t, tick_s) <= k}


def _rebuild(
    bus: Bus,
    keys: Keys,
    merger: Merger,
    run: RunSettings,
    k: int,
    gone: set[str],
    bad: BadMessages,
    inbound: ByteCounter,
) -> _Resume:
    """Every robot's layer from its snapshot (a fresh layer per robot); robots gone have none
    and are dropped (what they mapped went with the old merger). The agents are idle
    meanwhile: they wait for the clock, which waits for this merger's done of tick k."""
    resume = _Resume(k, {}, {}, {}, {}, {})
    for r in run.robots:
        if r in gone:
            merger.drop_robot(r, k)
            continue
        chunks = _snapshot_of(bus, keys, r, k, bad, inbound)
        for c in chunks:
            merger.on_delta(c.delta, ack=False)
        head = chunks[0]
        merger.resume_robot(head.status)
        resume.markers[r] = head.marker
        resume.received[r] = head.marker.sent
        resume.sent[r] = head.received
        resume.cells[r] = sum(c.delta.index.size for c in chunks)
        resume.snapshot_bytes[r] = inbound.fleet_bytes("up").get(r, 0)
    log.info(
        "merger: restarted at tick %d; layers rebuilt from snapshots: %s",
        k,
        ", ".join(f"{r} {n} cells" for r, n in resume.cells.items()),
    )
    return resume


def _snapshot_of(
    bus: Bus, keys: Keys, robot: str, k: int, bad: BadMessages, inbound: ByteCounter
) -> list[SnapshotChunk]:
    """The robot's snapshot after tick k, whole (every chunk, one seq), asked up to
    SNAPSHOT_TRIES times; RuntimeError naming the robot if it never comes whole."""
    key = keys.robot(robot, "snapshot")
    why = "no reply"
    for _ in range(SNAPSHOT_TRIES):
        bus.counter.add(robot, "snapshot_query", 0)  # a query has no payload
        chunks = []
        for payload in bus.query(key, SNAPSHOT_TIMEOUT_S):
            inbound.add(robot, "snapshot", len(payload))
            try:
                chunks.append(SnapshotChunk.decode(payload))
            except DecodeError as e:
                bad.drop(key, e.reason, str(e))
        why = _incomplete(chunks, robot, k)
        if not why:
            return sorted(chunks, key=lambda c: c.chunk)
        log.warning("merger: snapshot of %s: %s; asking again", robot, why)
    raise RuntimeError(
        f"merger restart: robot {robot} gave no whole snapshot after tick {k} "
        f"({why}, {SNAPSHOT_TRIES} tries of {SNAPSHOT_TIMEOUT_S:.0f} s)"
    )


def _incomplete(chunks: list[SnapshotChunk], robot: str, k: int) -> str:
    """Why chunks are not one whole snapshot of robot after tick k ("" if they are)."""
    if not chunks:
        return "no reply"
    head = chunks[0]
    if any(c.robot != robot for c in chunks):
        return "a chunk of another robot"
    if sorted(c.chunk for c in chunks) != list(range(head.chunks)):
        return f"{len(chunks)} chunks of {head.chunks}"
    if any(
        (c.marker, c.delta.seq, c.chunks) != (head.marker, head.delta.seq, head.chunks)
        for c in chunks
    ):
        return "chunks of different snapshots"
    if head.marker.tick != k:
        return f"taken after tick {head.marker.tick}, not {k}"
    return ""


class _MergerLoop:
    """The merger stepping on the robots' tick markers: its handlers hold the markers and link
    states by tick, count what each robot sent, apply deltas, scans, poses and statuses as they
    come, and answer resume queries; run() handles each tick whose markers are in.

    Parameters
    ----------
    node : the merger's node runtime.
    keys : the run's keys.
    merger : the merger core.
    run : the run's settings.
    inbound : what came up from each robot (fleet bytes).
    links : each robot's downlink.
    gone_before : robots whose agents went before this merger started (a restarted one).
    """

    def __init__(
        self,
        node: NodeRuntime,
        keys: Keys,
        merger: Merger,
        run: RunSettings,
        inbound: ByteCounter,
        links: dict[str, LinkSender],
        gone_before: set[str],
    ):
        self.node, self.bus, self.keys, self.merger = node, node.bus, keys, merger
        self.inbound, self.links = inbound, links
        self.robots = list(run.robots)
        self.alive: set[str] = set()
        # Robots not seen yet are waited for: the sim starts tick 0 once every token has
        # reached it, and this session may learn of one later (seen under load: tick 0 merged
        # without a robot's first delta, and the run went another way).
        late = run.join_times()
        self.unseen = set(self.robots) - set(gone_before) - set(late)
        for r in late:
            merger.await_robot(r)
        self.entries = _Entries(run.entry_ticks(merger.tick_s))
        self.received = {r: 0 for r in self.robots}  # fleet messages received per robot
        self.sent = {r: 0 for r in self.robots}
        self.markers: dict[int, dict[str, TickMarker]] = {}
        has_range = next(iter(links.values())).config.has_reachability
        self.link_states: dict[int, dict[str, LinkState]] | None = {} if has_range else None
        self.outboxes = {r: Outbox(r) for r in self.robots}
        # Robots whose liveliness token went, dropped when the next tick runs without them:
        # agents also leave once the run has ended, and those are not lost (nor counted).
        self.gone: set[str] = set()
        self.k = 0
        self.ended = False
        self.ros2 = (
            Ros2Bridge(run.ros2_router, run.ros2_domain, run.ros2_distro, self.robots)
            if run.ros2_router
            else None
        )
        for channel in MERGER_HEARS:  # counted before they are decoded (see on_robot)
            node.on_message(keys.robots_all(channel), bytes, self.on_robot)
        node.on_message(keys.clock, Clock.decode, self.on_clock)
        node.on_message(keys.control, Control.decode, self.on_control)
        node.on_query(keys.robots_all("resume"), self.on_resume)  # an agent entering
        node.on_nodes(self.joined, self.left)

    def resume_at(self, resume: _Resume) -> None:
        """A restarted merger takes the tick protocol up at its rebuilt tick."""
        self.k = resume.k
        self.markers[self.k] = dict(resume.markers)
        self.received.update(resume.received)
        self.sent.update(resume.sent)

    # --- handlers ------------------------------------------------------------------------
    def joined(self, node_id: str) -> None:
        self.alive.add(node_id)
        self.unseen.discard(node_id)

    def left(self, node_id: str) -> None:
        self.alive.discard(node_id)
        self.unseen.discard(node_id)
        if node_id == "sim":
            self.ended = True
        elif node_id in self.received:
            log.warning("merger: robot %s left at tick %d", node_id, self.k)
            self.gone.add(node_id)
            self.entries.coming.discard(node_id)

    def on_clock(self, clock: Clock, _key: str) -> None:
        if clock.end:
            if clock.end_reason == "robots_lost":  # the last ones went mid-run
                self._drop_gone()
            self.ended = True

    def on_control(self, control: Control, _key: str) -> None:
        log.warning(
            "merger: exploration %s at tick %d", "paused" if control.paused else "resumed", self.k
        )
        self.merger.set_paused(control.paused)

    def on_resume(self, ev) -> None:
        self.entries.answer(self.bus, ev, self.k, self.keys, self.merger, self.received, self.sent)

    def on_robot(self, payload: bytes, key: str) -> None:
        """A robot's message: counted (fleet channels) even if malformed, so the tick never
        waits for it, then decoded and applied."""
        try:
            robot, channel = self.keys.split_robot_key(key)
        except ValueError as e:
            raise DecodeError("bad_key", str(e)) from e
        if robot not in self.received:
            raise DecodeError("unknown_robot", robot)
        if channel in FLEET_UP:
            self.received[robot] += 1
            self.inbound.add(robot, channel, len(payload))
        msg = _DECODE[channel](payload)
        if msg.robot != robot:
            raise DecodeError("wrong_robot", f"message of {msg.robot} on {key}")
        merger = self.merger
        if channel == "tick":
            self.markers.setdefault(msg.tick, {})[robot] = msg
        elif channel == "link":
            if self.link_states is not None:
                self.link_states.setdefault(msg.tick, {})[robot] = msg
        elif channel == "delta":
            try:
                merger.on_delta(msg)
            except SeqAheadError as e:
                raise DecodeError("seq_ahead", str(e)) from e
            except SubmapError as e:
                raise DecodeError("submap", str(e)) from e
            except ValueError as e:  # a delta of another cell model: dropped, nothing applied
                raise DecodeError("cell_model", str(e)) from e
        elif channel == "fscan":
            try:
                merger.on_fscan(msg)
            except ValueError as e:  # the run does not forward scans
                raise DecodeError("encoding", str(e)) from e
        elif channel == "pose":
            merger.on_pose(msg)
        elif channel == "status":
            merger.on_status(msg)

    # --- ticks ---------------------------------------------------------------------------
    def run(self, crash_k: int | None) -> bool:
        """Handle ticks until the run ends (False), or until tick crash_k is ready (True:
        crash then, before handling it)."""
        while True:
            self.node.step()
            if self.ended:
                return False
            while self._tick_ready():
                if self.k == crash_k:
                    return True
                self._tick()

    def _tick_ready(self) -> bool:
        """Tick k can run: every robot in the run has sent its marker of k, and every message
        it announced; with a range limit, the sim's link states of k are in."""
        k = self.k
        live = self.entries.waited_for(
            k, self.robots, self.alive, self.unseen, self.merger, self.markers
        )
        if not live:
            return False
        have = self.markers.get(k, {})
        states = self.link_states
        if states is not None and not all(r in states.get(k, {}) for r in self.robots):
            return False  # the sim's link states of tick k decide what may go down
        return all(r in have and self.received[r] >= have[r].sent for r in live)

    def _to_ros2(self, k: int, last: bool = False) -> None:
        """The merged map, the frontiers, the goals and each robot's map and pose as ROS 2
        topics (last: the run's final map, whole, as map.npz holds it)."""
        merger = self.merger
        g = merger.fusion.grid
        if not (g.shape[0] and g.shape[1]):
            return
        self.ros2.publish(
            ros_occupancy(merger.fusion.classes()),
            g.i0,
            g.j0,
            g.spec.resolution_m,
            k * merger.tick_s,
            {r: self._robot_view(r) for r in self.robots},
            merger.frontier_xy_m,
            last=last,
        )

    def _robot_view(self, robot: str) -> RobotView:
        """A robot's own map (cropped to its known cells, as nodes/layers.npz holds it) and,
        once it is in the main cluster, its pose, alignment and goal."""
        merger = self.merger
        layer = merger.layers[robot]
        box = nonzero_box(layer["known"]) if layer.shape[0] and layer.shape[1] else None
        view = RobotView()
        if box is not None:
            r0, r1, c0, c1 = box
            cells = merger.model.classify_grid(layer, np.s_[r0:r1, c0:c1])
            view.own_map = (ros_occupancy(cells), layer.i0 + c0, layer.j0 + r0)
        main = merger.graph.main.members
        if robot in main and robot not in merger.away and merger.poses[robot] is not None:
            view.alignment, view.local_pose = main[robot], merger.poses[robot]
            view.pose = merger.global_pose(robot)
            view.goal_xy = merger.targets[robot]
        return view

    def publish_final(self) -> None:
        """After the outputs: the run's final map on the ROS 2 topics (it stays latched)."""
        if self.ros2 is not None:
            self.merger._fuse()
            self._to_ros2(self.k, last=True)

    def close(self) -> None:
        if self.ros2 is not None:
            self.ros2.close()

    def _drop_gone(self) -> None:
        for robot in sorted(self.gone):
            self.merger.drop_robot(robot, self.k)
        self.gone.clear()

    def _tick(self) -> None:
        k, merger, bus, keys = self.k, self.merger, self.bus, self.keys
        self._drop_gone()
        self.entries.enter(k, merger, self.markers)
        have = self.markers.pop(k, {})
        states = self.link_states.pop(k, {}) if self.link_states is not None else {}
        out, explored, update = merger.tick(k)
        for robot, channel, msg in out:
            self.outboxes[robot].put(channel, msg)
        for r in self.robots:
            link = self.links[r]
            if r in states:
                link.set_reachable(k, states[r].reachable)
            for channel, payload in self.outboxes[r].take(k, Budget.of(link, k)):
                link.send(k, channel, payload)
            for channel, payload in link.due(k):
                bus.publish(keys.robot(r, channel), payload, r, channel)
                self.sent[r] += 1
        if update is not None:
            up = self.inbound.fleet_bytes("up")
            down = bus.counter.fleet_bytes("down")
            stats = {
                r: [up.get(r, 0), down.get(r, 0), merger.states[r], merger.newest_data_tick[r]]
                for r in self.robots
            }
            update = type(update)(**{**update.__dict__, "stats": stats})
            bus.publish(keys.map, update.encode())
            if self.ros2 is not None:
                self._to_ros2(k)
        drained = all(m.pending == 0 and not m.going_home for m in have.values())
        bus.publish(keys.done, Done(k, dict(self.sent), explored, drained).encode())
        self.k += 1


@dataclass
class _Entries:
    """Robots entering the run after tick 0: a late joiner, or an agent back after a crash or
    a freeze. Each asks for the merger's copy of its map first (a resume query), then for its
    entry tick from the sim. The merger waits for its marker from a tick run.joins or
    run.faults plan; another enters at the first tick whose marker from it is in when the
    tick runs."""

    planned: dict[str, list[int]]  # robot: entry ticks after tick 0 (run.entry_ticks)
    coming: set[str] = field(default_factory=set)  # asked to resume, not entered yet

    def waited_for(
        self,
        k: int,
        robots: list[str],
        alive: set[str],
        unseen: set[str],
        merger: Merger,
        markers: dict,
    ) -> list[str]:
        """The robots whose markers tick k waits for."""
        live = [r for r in robots if r not in merger.away and (r in alive or r in unseen)]
        return live + [
            r
            for r in robots
            if r in self.coming and (k in self.planned.get(r, ()) or r in markers.get(k, {}))
        ]

    def enter(self, k: int, merger: Merger, markers: dict) -> None:
        """Tick k runs: robots coming whose marker of k is in enter at it."""
        for r in sorted(self.coming):
            if r in markers.get(k, {}):
                self.coming.discard(r)
                merger.enter_robot(r, k)
                log.info("merger: robot %s enters at tick %d", r, k)

    def answer(
        self,
        bus: Bus,
        ev,
        k: int,
        keys: Keys,
        merger: Merger,
        received: dict[str, int],
        sent: dict[str, int],
    ) -> None:
        """Answer a resume query, asked while tick k is next, with the merger's copy of the
        robot's map, in chunks (DecodeError: a query on no robot's key)."""
        try:
            robot, channel = keys.split_robot_key(ev.key)
            if robot not in received or channel != "resume":
                raise ValueError(f"no robot of the run resumes on {ev.key}")
        except ValueError as e:
            raise DecodeError("bad_key", str(e)) from e
        if robot not in merger.away:  # a robot in the run asks: it is dropped, and enters again
            merger.drop_robot(robot, k)
        self.coming.add(robot)
        seq = merger.newest_seq[robot]
        pose = merger.poses[robot] or (0.0, 0.0, 0.0)
        patches = whole_grid_patches(merger.maps[robot].sent_layer(), SNAPSHOT_CHUNK_CELLS)
        # The robot takes these cells up as the map it resumes from, and starts its submaps
        # anew: the layer keeps them as they are, and its old submaps go.
        merger.maps[robot].resume_from(seq + 1)
        payloads = [
            ResumeChunk(
                robot,
                pose,
                merger.pose_ticks[robot],
                seq + 1,
                received[robot],
                sent[robot],
                n,
                len(patches),
                Delta.of_cells(
                    robot,
                    max(seq, 0),
                    max(merger.pose_ticks[robot], 0),
                    pose,
                    p,
                    merger.model.wire_value_type,
                ),
            ).encode()
            for n, p in enumerate(patches)
        ]
        bus.reply(ev.query, payloads, robot, "resume")
        log.info(
            "merger: robot %s resumes from %d cells (%d bytes)",
            robot,
            sum(p.index.size for p in patches),
            sum(map(len, payloads)),
        )


def _write_outputs(
    out: Path,
    merger: Merger,
    bus: Bus,
    bad: BadMessages,
    inbound: ByteCounter,
    links: dict[str, LinkSender],
    crashed_at: int | None = None,
    resume: _Resume | None = None,
) -> None:
    """Map, layers, facts and goal log into out. A merger about to crash (at tick crashed_at)
    writes only its facts, with its goal log, to nodes/merger_crashed.json; its restarted self
    (resume) adds them to its own."""
    nodes = out / "nodes"
    nodes.mkdir(parents=True, exist_ok=True)
    merger._fuse()
    facts = _facts(merger, bus, bad, inbound, links)
    if crashed_at is not None:
        facts.update(crashed_at_tick=crashed_at, goal_log=merger.goal_log)
        (nodes / "merger_crashed.json").write_text(json.dumps(facts))
        return
    goal_log = merger.goal_log
    if resume is not None:
        before = json.loads((nodes / "merger_crashed.json").read_text())
        goal_log = [tuple(row) for row in before.pop("goal_log")] + goal_log
        del before["crashed_at_tick"]
        facts = add_facts(before, facts, _STATE_FACTS)
        facts["restarts"] = [
            {
                "time_s": round(resume.k * merger.tick_s, 6),
                "cells": resume.cells,
                "snapshot_bytes": resume.snapshot_bytes,
            }
        ]
    values, known = merger.fusion.display()
    g = merger.fusion.grid
    save_npz(
        out / "map.npz", values, known, g.spec.resolution_m, g.i0, g.j0, merger.fusion.alignments
    )
    save_cells(nodes / "layers.npz", merger.sent_layers())
    (nodes / "merger.json").write_text(json.dumps(facts, indent=1))
    _write_goal_log(nodes / "goals.csv", goal_log)


def _facts(
    merger: Merger, bus: Bus, bad: BadMessages, inbound: ByteCounter, links: dict[str, LinkSender]
) -> dict:
    """What the merger counted, for nodes/merger.json (the orchestrator's metrics read it)."""
    graph = merger.graph
    undone = {
        id(u.merge): {
            "undone_at_s": u.time_s,
            "undone_conflicts": None if u.conflicts is None else list(u.conflicts),
            "undone_sightings": None
            if u.sightings is None
            else [u.sightings.supports, u.sightings.contradictions],
        }
        for u in graph.undone
    }
    nknown = merger.fusion.grid["nknown"]
    seen = int((nknown > 0).sum())
    return {
        "overlap_ratio": round(int((nknown > 1).sum()) / seen, 6) if seen else 0.0,
        "merges": [
            {
                "time_s": m.time_s,
                "target": m.target,
                "source": m.source,
                "T": list(m.T),
                "score": m.score,
                **undone.get(id(m), {}),
            }
            for m in graph.merges
        ],
        "merges_rejected": graph.rejected,
        "merges_rejected_by": graph.rejected_by,
        "first_merge_s": graph.first_merge_s,
        "start_alignments": {r: list(T) for r, T in merger.start_alignments().items()},
        "clusters": [sorted(c.members) for c in graph.clusters],
        "cluster_start_alignments": {
            anchor: {r: list(T) for r, T in members.items()}
            for anchor, members in merger.cluster_start_alignments().items()
        },
        "alignment_work": graph.alignment_work,
        "bytes_received": inbound.fleet_bytes("up"),
        "messages_received": inbound.fleet_messages("up"),
        "bytes_sent": bus.counter.fleet_bytes("down"),
        "messages_sent": bus.counter.fleet_messages("down"),
        "by_channel": bus.counter.by_channel(),
        "cells_applied": merger.cells_applied,
        "bad_messages": dict(bad.by_reason),
        "cpu_s": time.process_time(),
        "assign_compute_s": merger.assign_compute_s,
        "flips_deferred": merger.flips_deferred,
        "set_aside_lifts": merger.set_aside_lifts,
        "idle_with_frontier_s": merger.idle_with_frontier_s,
        **_frontier_facts(merger.frontier_cells()),
        "robots_lost": dict(merger.lost),
        "robots_entered": dict(merger.entered),
        "paused_s": round(merger.paused_ticks * merger.tick_s, 6),
        "downlink": {r: link.facts() for r, link in links.items()},
        "joint_graph": None if merger.joint is None else merger.joint.facts(),
    }


def _frontier_facts(cells: dict[str, int]) -> dict[str, int]:
    return {
        "frontier_cells_at_end": cells["reachable"] + cells["unreachable"],
        "frontier_cells_unreachable_at_end": cells["unreachable"],
    }


# Facts of the merger's final state, not counts: after a restart the restarted merger's hold.
_STATE_FACTS = (
    "overlap_ratio",
    "clusters",
    "start_alignments",
    "cluster_start_alignments",
    "frontier_cells_at_end",
    "frontier_cells_unreachable_at_end",
)


def _write_goal_log(path: Path, rows: list[tuple]) -> None:
    """The merger's goal history: one row per goal sent, stopped, reached or unreachable."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "robot", "goal_id", "event", "x_m", "y_m"])
        for t, robot, goal_id, event, x, y in rows:
            w.writerow([t, robot, goal_id, event, round(x, 3), round(y, 3)])
