"""The agent node: one robot's core in a Zenoh session, stepping on the sim's clock."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from agents.agent import Agent
from agents.config import AgentConfig
from gridmap.cells import cell_model
from gridmap.mapio import write_ros_map
from transport.accounting import BadMessages
from transport.bus import Bus
from transport.codec import DecodeError
from transport.encodings import encoding
from transport.keys import Keys
from transport.messages import Ack, Clock, Goal, Scan, TickMarker
from transport.settings import RunSettings

log = logging.getLogger(__name__)


def run_agent(run: RunSettings, config: AgentConfig, robot_id: str, tick_s: float,
              scan_every_ticks: int) -> int:
    """Run one robot until the sim ends the run (or disappears)."""
    if robot_id not in run.robots:
        raise ValueError(f"robot {robot_id!r} is not one of the run's robots {run.robots}")
    keys = Keys(run.run_id)
    agent = Agent(robot_id, config, tick_s, cell_model(run.cell_model), encoding(run.encoding))
    bus = Bus(keys, robot_id, run.hub)
    bad = BadMessages(robot_id)
    try:
        for channel in ("scan", "goal", "ack"):
            bus.subscribe(keys.robot(robot_id, channel))
        bus.subscribe(keys.clock)
        bus.watch_nodes()
        bus.announce_alive()
        record = Path(run.out_dir) / "deltas" if config.record_deltas else None
        if record is not None:
            record.mkdir(parents=True, exist_ok=True)
        _loop(bus, keys, agent, scan_every_ticks, bad, record)
        _write_outputs(Path(run.out_dir), agent, bus, bad)
    finally:
        bus.close()
    return 0


def _loop(bus: Bus, keys: Keys, agent: Agent, scan_every: int, bad: BadMessages,
          record: Path | None) -> None:
    rid = agent.robot_id
    clocks: dict[int, Clock] = {}
    scans: dict[int, Scan] = {}
    received = 0  # merger -> this robot messages
    sent = 0  # this robot -> merger fleet messages
    odom = (0.0, 0.0, 0.0)
    k = 0
    while True:
        ev = bus.next_event()
        if ev is not None:
            if ev.kind == "left" and ev.key == "sim":
                return
            if ev.kind != "msg":
                continue
            try:
                if ev.key == keys.clock:
                    clock = Clock.decode(ev.payload)
                    if clock.end:
                        return
                    clocks[clock.tick] = clock
                elif ev.key.endswith("/scan"):
                    scan = Scan.decode(ev.payload)
                    scans[scan.tick] = scan
                else:
                    received += 1  # counted even if malformed, so the tick never waits for it
                    if ev.key.endswith("/goal"):
                        agent.on_goal(Goal.decode(ev.payload))
                    else:
                        agent.on_ack(Ack.decode(ev.payload))
            except DecodeError as e:
                bad.drop(ev.key, e.reason, str(e))
        while k in clocks and (k % scan_every or k in scans) and \
                received >= clocks[k].merger_sent.get(rid, 0):
            clocks.pop(k)
            scan = scans.pop(k, None)
            if scan is not None:
                odom = scan.odom
            out, cmd = agent.step(k, scan, odom)
            for channel, msg in out:
                payload = msg.encode()
                bus.publish(keys.robot(rid, channel), payload, rid, channel)
                sent += 1
                if record is not None and channel == "delta":
                    (record / f"{rid}-{msg.seq:06d}.bin").write_bytes(payload)
            bus.publish(keys.robot(rid, "cmd"), cmd.encode(), rid, "cmd")
            bus.publish(keys.robot(rid, "tick"), TickMarker(rid, k, sent).encode(), rid, "tick")
            k += 1


def _write_outputs(out: Path, agent: Agent, bus: Bus, bad: BadMessages) -> None:
    (out / "robots").mkdir(parents=True, exist_ok=True)
    (out / "nodes").mkdir(parents=True, exist_ok=True)
    g = agent.grid
    res = g.spec.resolution_m
    write_ros_map(out / "robots" / f"{agent.robot_id}.yaml", agent.model.classify_grid(g),
                  res, (g.i0 * res, g.j0 * res))
    facts = {"bytes_sent": bus.counter.fleet_bytes("up").get(agent.robot_id, 0),
             "messages_sent": bus.counter.fleet_messages("up").get(agent.robot_id, 0),
             "by_channel": bus.counter.by_channel(), "distance_m": agent.distance_m,
             "cells_updated": agent.cells_updated, "bad_messages": dict(bad.by_reason),
             "final_state": agent.state, "scans_matched": agent.scans_matched,
             "cpu_s": time.process_time()}
    np.save(out / "nodes" / f"{agent.robot_id}_trajectory.npy", np.asarray(agent.trajectory))
    (out / "nodes" / f"{agent.robot_id}.json").write_text(json.dumps(facts, indent=1))
