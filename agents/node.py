"""The agent node: one robot's core in a Zenoh session, stepping on the sim's clock."""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from pathlib import Path

import numpy as np

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.gridmap.cells import cell_model
from fleetmap.gridmap.mapio import save_cells, write_ros_map
from fleetmap.gridmap.warmup import warm_kernels
from fleetmap.transport.accounting import BadMessages
from fleetmap.transport.bus import Bus
from fleetmap.transport.codec import DecodeError
from fleetmap.transport.encodings import encoding
from fleetmap.transport.keys import ROBOT_HEARS, ROBOT_SENDS, Keys
from fleetmap.transport.link import PERFECT_LINK, UP, Budget, LinkConfig, LinkSender
from fleetmap.transport.messages import (
    Ack,
    Clock,
    Goal,
    LinkState,
    Scan,
    SnapshotChunk,
    Status,
    TickMarker,
)
from fleetmap.transport.network import OPEN, NetworkSettings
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
) -> int:
    """Run one robot until the sim ends the run (or disappears)."""
    if robot_id not in run.robots:
        raise ValueError(f"robot {robot_id!r} is not one of the run's robots {run.robots}")
    warm_kernels()  # before it reports ready, not in its first ticks
    keys = Keys(run.run_id)
    agent = Agent(
        robot_id,
        config,
        tick_s,
        cell_model(run.cell_model),
        encoding(run.encoding),
        link,
        rank=run.robots.index(robot_id),
    )
    uplink = LinkSender.for_robot(link, tick_s, run.seed, run.robots.index(robot_id), UP)
    bus = Bus(keys, robot_id, run.hub, network=network)
    bad = BadMessages(robot_id)
    try:
        for channel in ROBOT_HEARS:
            bus.subscribe(keys.robot(robot_id, channel))
        bus.subscribe(keys.clock)
        bus.serve(keys.robot(robot_id, "snapshot"))  # a restarted merger asks for the map
        bus.watch_nodes()
        bus.wait_for_subscribers([keys.robot(robot_id, c) for c in SENT_CHANNELS])
        bus.announce_alive()
        record = Path(run.out_dir) / "deltas" if config.record_deltas else None
        if record is not None:
            record.mkdir(parents=True, exist_ok=True)
        pending = [0]
        crash_at = run.crash_times().get(robot_id)
        crash_k = None if crash_at is None else crash_tick(crash_at, tick_s)
        crashed = _loop(bus, keys, agent, uplink, scan_every_ticks, bad, record, pending, crash_k)
        _write_outputs(Path(run.out_dir), agent, uplink, bus, bad, pending[0])
        if crashed and crash_k is not None:
            _crash(robot_id, crash_k)
    finally:
        bus.close()
    return 0


def _crash(robot_id: str, k: int) -> None:
    """Die as a crashed process does: no goodbye on the wire, the session torn down by the OS,
    so the others see the liveliness token go. The counts and maps were written just before,
    so the run's outputs stay whole."""
    log.warning("agent %s: crashing at tick %d, as run.faults asks", robot_id, k)
    logging.shutdown()
    os.kill(os.getpid(), signal.SIGKILL)


def _loop(
    bus: Bus,
    keys: Keys,
    agent: Agent,
    uplink: LinkSender,
    scan_every: int,
    bad: BadMessages,
    record: Path | None,
    pending: list[int],
    crash_k: int | None,
) -> bool:
    """Step on the sim's clock until the run ends, or until tick crash_k is in hand (then
    True, before the tick is done: the sim and the merger wait for it until the robot's
    liveliness token goes, so every run drops the robot at that same tick); pending[0] is what
    the last tick marker reported (acks arriving after it, in any order, do not change the
    outputs)."""
    rid = agent.robot_id
    clocks: dict[int, Clock] = {}
    scans: dict[int, Scan] = {}
    links: dict[int, LinkState] | None = {} if uplink.config.has_reachability else None
    capped = uplink.config.constrained
    received = 0  # merger -> this robot messages
    sent = 0  # this robot -> merger fleet messages
    odom = (0.0, 0.0, 0.0)
    k = 0
    while True:
        ev = bus.next_event()
        if ev is not None:
            if ev.kind == "left" and ev.key == "sim":
                return False
            if ev.kind == "query":
                # Between ticks, so the grid, the counts and the marker agree: tick k - 1 done.
                marker = TickMarker(rid, k - 1, sent, pending[0])
                _answer_snapshot(bus, ev.query, agent, marker, received)
                continue
            if ev.kind != "msg":
                continue
            try:
                if ev.key == keys.clock:
                    clock = Clock.decode(ev.payload)
                    if clock.end:
                        return False
                    clocks[clock.tick] = clock
                elif ev.key.endswith("/scan"):
                    scan = Scan.decode(ev.payload)
                    scans[scan.tick] = scan
                    if scan.tick == k and k != crash_k:
                        agent.match_ahead(scan)  # while the merger handles the last tick
                elif ev.key.endswith("/link"):
                    state = LinkState.decode(ev.payload)
                    if links is not None:
                        links[state.tick] = state
                else:
                    received += 1  # counted even if malformed, so the tick never waits for it
                    if ev.key.endswith("/goal"):
                        agent.on_goal(Goal.decode(ev.payload))
                    else:
                        agent.on_ack(Ack.decode(ev.payload))
            except DecodeError as e:
                bad.drop(ev.key, e.reason, str(e))
            except Exception as e:  # one message must not end the robot
                bad.failed(ev.key, e)
        while _tick_ready(k, clocks, scans, links, scan_every, received, rid):
            if k == crash_k:
                return True
            clock = clocks.pop(k)
            if clock.drain and not agent.draining:
                agent.start_drain()
            if links is not None:
                state = links.pop(k)
                uplink.set_reachable(k, state.reachable)
                agent.on_link(state)
            scan = scans.pop(k, None)
            if scan is not None:
                odom = scan.odom
            budget = Budget.of(uplink, k) if capped else None
            out, cmd = agent.step(k, scan, odom, budget)
            for channel, msg in out:
                payload = msg.encode()
                uplink.send(k, channel, payload)
                if record is not None and channel == "delta":
                    (record / f"{rid}-{msg.seq:06d}.bin").write_bytes(payload)
            for channel, payload in uplink.due(k):
                bus.publish(keys.robot(rid, channel), payload, rid, channel)
                sent += 1
            bus.publish(keys.robot(rid, "cmd"), cmd.encode(), rid, "cmd")
            pending[0] = agent.pending_cells
            bus.publish(
                keys.robot(rid, "tick"), TickMarker(rid, k, sent, pending[0]).encode(), rid, "tick"
            )
            k += 1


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


def _tick_ready(
    k: int, clocks: dict, scans: dict, links: dict | None, scan_every: int, received: int, rid: str
) -> bool:
    """Tick k can run: its clock, its scan, its link state (with a range limit) and every
    message the merger announced are in hand."""
    clock = clocks.get(k)
    if clock is None or received < clock.merger_sent.get(rid, 0):
        return False
    if k % scan_every == 0 and k not in scans:
        return False
    return links is None or k in links


def _write_outputs(
    out: Path, agent: Agent, uplink: LinkSender, bus: Bus, bad: BadMessages, pending_cells: int
) -> None:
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
    facts = {
        "bytes_sent": bus.counter.fleet_bytes("up").get(agent.robot_id, 0),
        "messages_sent": bus.counter.fleet_messages("up").get(agent.robot_id, 0),
        "by_channel": bus.counter.by_channel(),
        "distance_m": agent.distance_m,
        "cells_updated": agent.cells_updated,
        "bad_messages": dict(bad.by_reason),
        "final_state": agent.state,
        "scans_matched": agent.scans_matched,
        "loops_closed": agent.loops_closed,
        "map_rebuilds": agent.slam.map_rebuilds,
        "pending_cells": pending_cells,
        "uplink": uplink.facts(),
        "cpu_s": time.process_time(),
    }
    save_cells(out / "robots" / f"{agent.robot_id}_cells.npz", {agent.robot_id: g})
    np.save(out / "nodes" / f"{agent.robot_id}_trajectory.npy", np.asarray(agent.trajectory))
    (out / "nodes" / f"{agent.robot_id}.json").write_text(json.dumps(facts, indent=1))
