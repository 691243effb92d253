"""The merger node: the merger core in a Zenoh session, stepping on the agents' tick markers."""

from __future__ import annotations

import csv
import json
import logging
import time
from pathlib import Path

from gridmap.cells import cell_model
from gridmap.mapio import save_cells, save_npz
from gridmap.transform import Pose2
from gridmap.warmup import warm_kernels
from merger.config import MergerConfig
from merger.merger import Merger
from transport.accounting import BadMessages, ByteCounter
from transport.bus import Bus
from transport.codec import DecodeError
from transport.encodings import encoding
from transport.keys import FLEET_UP, Keys
from transport.link import DOWN, PERFECT_LINK, Budget, LinkConfig, LinkSender, Outbox
from transport.messages import (
    Clock,
    Delta,
    Done,
    ForwardedScan,
    LinkState,
    PoseEstimate,
    Status,
    TickMarker,
)
from transport.settings import RunSettings

log = logging.getLogger(__name__)
_DECODE = {"delta": Delta.decode, "fscan": ForwardedScan.decode, "pose": PoseEstimate.decode,
           "status": Status.decode, "tick": TickMarker.decode, "link": LinkState.decode}


def known_alignments(run: RunSettings) -> dict[str, Pose2] | None:
    """T_global_r with known starts (the global frame is the world frame), else None."""
    if not run.known_starts:
        return None
    if len(run.starts) != len(run.robots):
        raise ValueError(f"{len(run.robots)} robots but {len(run.starts)} start poses")
    return {r: tuple(s) for r, s in zip(run.robots, run.starts, strict=True)}


def run_merger(run: RunSettings, config: MergerConfig, tick_s: float,
               link: LinkConfig = PERFECT_LINK) -> int:
    warm_kernels()  # before it reports ready, not in its first ticks
    keys = Keys(run.run_id)
    merger = Merger(list(run.robots), config, tick_s, known_alignments(run),
                    cell_model(run.cell_model), scans=encoding(run.encoding).cells == "scans")
    bus = Bus(keys, "merger", run.hub)
    bad = BadMessages("merger")
    try:
        for channel in _DECODE:
            bus.subscribe(keys.robots_all(channel))
        bus.subscribe(keys.clock)
        bus.watch_nodes()
        bus.wait_for_subscribers([keys.robot(r, c) for r in run.robots for c in ("goal", "ack")]
                                 + [keys.done])
        bus.announce_alive()
        inbound = ByteCounter()
        links = {r: LinkSender.for_robot(link, tick_s, run.seed, idx, DOWN)
                 for idx, r in enumerate(run.robots)}
        _loop(bus, keys, merger, run, bad, inbound, links)
        _write_outputs(Path(run.out_dir), merger, bus, bad, inbound, links)
    finally:
        bus.close()
    return 0


def _loop(bus: Bus, keys: Keys, merger: Merger, run: RunSettings, bad: BadMessages,
          inbound: ByteCounter, links: dict[str, LinkSender]) -> None:
    robots = list(run.robots)
    alive: set[str] = set()
    received = {r: 0 for r in robots}  # fleet messages received per robot
    markers: dict[int, dict[str, TickMarker]] = {}
    link_states: dict[int, dict[str, LinkState]] | None = (
        {} if next(iter(links.values())).config.has_reachability else None)
    outboxes = {r: Outbox(r) for r in robots}
    sent = {r: 0 for r in robots}
    # Robots whose liveliness token went, dropped when the next tick runs without them: agents
    # also leave once the run has ended, and those are not lost (nor, in any run, counted).
    gone: set[str] = set()
    k = 0
    while True:
        ev = bus.next_event()
        if ev is not None:
            if ev.kind == "joined":
                alive.add(ev.key)
            elif ev.kind == "left":
                alive.discard(ev.key)
                if ev.key == "sim":
                    return
                if ev.key in robots:
                    log.warning("merger: robot %s left at tick %d", ev.key, k)
                    gone.add(ev.key)
            elif ev.key == keys.clock:
                try:
                    clock = Clock.decode(ev.payload)
                    if clock.end:
                        if clock.end_reason == "robots_lost":  # the last ones went mid-run
                            _drop(merger, gone, k)
                        return
                except DecodeError as e:
                    bad.drop(ev.key, e.reason, str(e))
            else:
                _on_robot_message(ev.key, ev.payload, keys, merger, received, markers, bad,
                                  inbound, link_states)
        while _tick_ready(k, robots, alive, markers, received, link_states):
            _drop(merger, gone, k)
            have = markers.pop(k, {})
            states = link_states.pop(k, {}) if link_states is not None else {}
            out, explored, update = merger.tick(k)
            for robot, channel, msg in out:
                outboxes[robot].put(channel, msg)
            for r in robots:
                link = links[r]
                if r in states:
                    link.set_reachable(k, states[r].reachable)
                for channel, payload in outboxes[r].take(k, Budget.of(link, k)):
                    link.send(k, channel, payload)
                for channel, payload in link.due(k):
                    bus.publish(keys.robot(r, channel), payload, r, channel)
                    sent[r] += 1
            if update is not None:
                up = inbound.fleet_bytes("up")
                down = bus.counter.fleet_bytes("down")
                stats = {r: [up.get(r, 0), down.get(r, 0), merger.states[r],
                             merger.newest_data_tick[r]] for r in robots}
                update = type(update)(**{**update.__dict__, "stats": stats})
                bus.publish(keys.map, update.encode())
            drained = all(m.pending == 0 for m in have.values())
            bus.publish(keys.done, Done(k, dict(sent), explored, drained).encode())
            k += 1


def _drop(merger: Merger, gone: set[str], k: int) -> None:
    for robot in sorted(gone):
        merger.drop_robot(robot, k)
    gone.clear()


def _on_robot_message(key: str, payload: bytes, keys: Keys, merger: Merger,
                      received: dict[str, int], markers: dict, bad: BadMessages,
                      inbound: ByteCounter, link_states: dict | None) -> None:
    try:
        robot, channel = keys.split_robot_key(key)
    except ValueError as e:
        bad.drop(key, "bad_key", str(e))
        return
    if robot not in received:
        bad.drop(key, "unknown_robot", robot)
        return
    if channel in FLEET_UP:
        received[robot] += 1  # counted even if malformed, so the tick never waits for it
        inbound.add(robot, channel, len(payload))
    try:
        msg = _DECODE[channel](payload)
        if msg.robot != robot:
            raise DecodeError("wrong_robot", f"message of {msg.robot} on {key}")
    except DecodeError as e:
        bad.drop(key, e.reason, str(e))
        return
    if channel == "tick":
        markers.setdefault(msg.tick, {})[robot] = msg
    elif channel == "link":
        if link_states is not None:
            link_states.setdefault(msg.tick, {})[robot] = msg
    elif channel == "delta":
        try:
            merger.on_delta(msg)
        except ValueError as e:  # a delta of another cell model: dropped, nothing applied
            bad.drop(key, "cell_model", str(e))
    elif channel == "fscan":
        try:
            merger.on_fscan(msg)
        except ValueError as e:  # the run does not forward scans
            bad.drop(key, "encoding", str(e))
    elif channel == "pose":
        merger.on_pose(msg)
    elif channel == "status":
        merger.on_status(msg)


def _tick_ready(k: int, robots: list[str], alive: set[str], markers: dict,
                received: dict[str, int], link_states: dict | None) -> bool:
    live = [r for r in robots if r in alive]
    if not live:
        return False
    have = markers.get(k, {})
    if link_states is not None and not all(r in link_states.get(k, {}) for r in robots):
        return False  # the sim's link states of tick k decide what may go down
    return all(r in have and received[r] >= have[r].sent for r in live)


def _write_outputs(out: Path, merger: Merger, bus: Bus, bad: BadMessages,
                   inbound: ByteCounter, links: dict[str, LinkSender]) -> None:
    merger._fuse()
    values, known = merger.fusion.display()
    g = merger.fusion.grid
    (out / "nodes").mkdir(parents=True, exist_ok=True)
    save_npz(out / "map.npz", values, known, g.spec.resolution_m, g.i0, g.j0,
             merger.fusion.alignments)
    save_cells(out / "nodes" / "layers.npz", merger.layers)
    graph = merger.graph
    nknown = g["nknown"]
    seen = int((nknown > 0).sum())
    facts = {"overlap_ratio": round(int((nknown > 1).sum()) / seen, 6) if seen else 0.0,
             "merges": [{"time_s": m.time_s, "target": m.target, "source": m.source,
                         "T": list(m.T), "score": m.score} for m in graph.merges],
             "merges_rejected": graph.rejected, "merges_rejected_by": graph.rejected_by,
             "first_merge_s": graph.first_merge_s,
             "clusters": [sorted(c.members) for c in graph.clusters],
             "alignment_work": graph.alignment_work,
             "bytes_received": inbound.fleet_bytes("up"),
             "messages_received": inbound.fleet_messages("up"),
             "bytes_sent": bus.counter.fleet_bytes("down"),
             "messages_sent": bus.counter.fleet_messages("down"),
             "by_channel": bus.counter.by_channel(), "cells_applied": merger.cells_applied,
             "bad_messages": dict(bad.by_reason), "cpu_s": time.process_time(),
             "assign_compute_s": merger.assign_compute_s,
             "flips_deferred": merger.flips_deferred,
             "set_aside_lifts": merger.set_aside_lifts,
             "robots_lost": dict(merger.lost),
             "downlink": {r: link.facts() for r, link in links.items()}}
    (out / "nodes" / "merger.json").write_text(json.dumps(facts, indent=1))
    _write_goal_log(out / "nodes" / "goals.csv", merger.goal_log)


def _write_goal_log(path: Path, rows: list[tuple]) -> None:
    """The merger's goal history: one row per goal sent, stopped, reached or unreachable."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "robot", "goal_id", "event", "x_m", "y_m"])
        for t, robot, goal_id, event, x, y in rows:
            w.writerow([t, robot, goal_id, event, round(x, 3), round(y, 3)])
