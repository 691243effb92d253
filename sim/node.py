"""The sim node: the clock of the run. It publishes the clock, waits for every agent's command
for the tick, moves the bodies, casts and sends the next tick's scans, then waits for the
merger's done for the tick before the next clock (docs/concepts.md: Ticks)."""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleetmap.gridmap.cells import FREE, OCCUPIED
from fleetmap.gridmap.mapio import write_ros_map
from fleetmap.gridmap.warmup import warm_kernels
from fleetmap.sim.config import SimConfig
from fleetmap.sim.link_state import reachable
from fleetmap.sim.log_player import LogPlayer, load_laser_log
from fleetmap.sim.scan_log import ScanLog
from fleetmap.sim.simulation import Simulation
from fleetmap.sim.worlds import load_world
from fleetmap.transport.accounting import BadMessages
from fleetmap.transport.bus import Bus
from fleetmap.transport.codec import DecodeError
from fleetmap.transport.keys import Keys
from fleetmap.transport.link import PERFECT_LINK, LinkConfig
from fleetmap.transport.messages import (
    Clock,
    Command,
    Done,
    Entry,
    EntryAsk,
    LinkState,
    Scan,
    Verdict,
)
from fleetmap.transport.network import OPEN, NetworkSettings
from fleetmap.transport.runtime import NodeRuntime
from fleetmap.transport.settings import RunSettings

log = logging.getLogger(__name__)
MERGER_RESTART_LIMIT_S = 120.0  # wall time a crashed merger has to come back in


def run_sim(
    run: RunSettings,
    config: SimConfig,
    verdict_every: int = 0,
    link: LinkConfig = PERFECT_LINK,
    network: NetworkSettings = OPEN,
    config_text: str = "",
) -> int:
    """Run the sim node until exploration ends, max sim time passes or the merger is gone
    (then, on constrained links, until the links have drained or link.drain_s passed)."""
    if config.log:
        return run_log_player(run, config, network, config_text)
    warm_kernels()  # before it reports ready, not in its first ticks
    world = load_world(config.world, run.seed, config.world_size_m, config.resolution_m)
    late = run.join_times()
    absent = frozenset(k for k, r in enumerate(run.robots) if r in late)
    sim = Simulation(world, list(run.starts), config, run.seed, absent)
    base = tuple(link.base) if link.base else tuple(run.starts[0][:2])

    def link_states(_k: int) -> list[tuple[bool, float]]:
        return [
            reachable(world.truth, base, p[:2], link.range_m, link.line_of_sight) for p in sim.poses
        ]

    keys = Keys(run.run_id)
    node = _open_node(keys, run, network, config_text)
    scan_log = ScanLog(run.robots, lambda i: sim.poses[i]) if config.record_scans else None
    try:
        end = _loop(
            node,
            keys,
            run,
            config,
            lambda _k: [(r, sim.odometry(i)) for i, r in enumerate(sim.scans())],
            sim.move,
            sim.angle_min,
            sim.angle_inc,
            config.lidar_max_range_m,
            round(config.max_sim_time_s / config.tick_s),
            verdict_every=verdict_every,
            link_states=link_states if link.has_reachability else None,
            drain_ticks=round(link.drain_s / config.tick_s),
            join_limit_s=network.join_limit_s,
            enter_body=sim.enter,
            scan_log=scan_log,
        )
        _write_outputs(Path(run.out_dir), sim, run, end, node.bad)
        if scan_log is not None:
            scan_log.save(
                Path(run.out_dir) / "nodes",
                sim.angle_min,
                sim.angle_inc,
                config.lidar_max_range_m,
                config.tick_s,
            )
    finally:
        node.close()
        sim.close()
    return 0


def _open_node(
    keys: Keys, run: RunSettings, network: NetworkSettings, config_text: str
) -> NodeRuntime:
    """The sim's session: the run's router on one host (no network.router), and the server of
    the run's configuration, so a node on another host needs only the router, the run id and
    its own id."""
    bus = Bus(keys, "sim", run.hub, is_hub=not network.router, network=network, robots=run.robots)
    if config_text:
        bus.serve_constant(keys.config, config_text.encode())
    return NodeRuntime(bus, BadMessages("sim"))


def run_log_player(
    run: RunSettings, config: SimConfig, network: NetworkSettings = OPEN, config_text: str = ""
) -> int:
    """The sim node replaying a log: each robot's scans and odometry come from its segment."""
    log = load_laser_log(
        config.log, len(run.robots), config.log_poses, config.odometry_alphas, run.seed
    )
    player = LogPlayer(log, config.log_max_range_m)
    keys = Keys(run.run_id)
    node = _open_node(keys, run, network, config_text)
    drain = round(config.log_drain_s / config.tick_s)
    n_ticks = player.n_ticks + drain
    last: dict[int, tuple] = {}

    def scans(k: int) -> list[tuple[np.ndarray, tuple]]:
        for idx in range(len(run.robots)):
            now = player.at(idx, k)
            if now is not None:
                last[idx] = now
        return [last[idx] for idx in range(len(run.robots))]

    def move(_commands) -> None:
        pass  # the log drives the robots

    try:
        angles = player.angles
        end = _loop(
            node,
            keys,
            run,
            config,
            scans,
            move,
            float(angles[0]),
            float(angles[1] - angles[0]),
            player.max_range_m,
            n_ticks,
            stop_on_explored=False,
            no_return_m=config.log_no_return_m,
            join_limit_s=network.join_limit_s,
        )
        reason, ticks, loop_wall_s = end.reason, end.ticks, end.loop_wall_s
        out = Path(run.out_dir) / "nodes"
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            out / "trajectories.npz",
            **{r: np.asarray(player.segments[k].corrected) for k, r in enumerate(run.robots)},
        )
        facts = {
            "end_reason": "log_end" if reason == "max_sim_time" else reason,
            "ticks": ticks,
            "sim_time_s": ticks * config.tick_s,
            "loop_wall_s": loop_wall_s,
            "log_ticks": player.n_ticks,
            "bad_messages": dict(node.bad.by_reason),
        }
        (out / "sim.json").write_text(json.dumps(facts, indent=1))
    finally:
        node.close()
    return 0


@dataclass
class _End:
    """How the sim loop ended: reason, exploration ticks, then the drain of the links."""

    reason: str
    ticks: int
    loop_wall_s: float
    drain_ticks: int = 0
    drained: bool = False
    unreachable_ticks: list[int] = field(default_factory=list)
    # robot: ticks it was out of the run (yet to join, or dropped): its body stood still
    out_of_run_ticks: dict[str, int] = field(default_factory=dict)


def _loop(
    node: NodeRuntime,
    keys: Keys,
    run: RunSettings,
    config: SimConfig,
    scans,
    move,
    angle_min: float,
    angle_inc: float,
    max_range_m: float,
    max_ticks: int,
    stop_on_explored: bool = True,
    verdict_every: int = 0,
    link_states=None,
    drain_ticks: int = 0,
    no_return_m: float | None = None,
    join_limit_s: float = 600.0,
    enter_body: Callable[[int], None] | None = None,
    scan_log: ScanLog | None = None,
) -> _End:
    """The tick protocol: clock and scans out, every command and the merger's done in, move.

    scans(k) -> [(ranges, odometry pose)] per robot; move([(v, w)]) applies the commands.
    verdict_every > 0: every so many ticks also wait for the monitor's verdict on the map
    update one period back, and end ("coverage") when it says stop.
    link_states(k) -> [(reachable, distance)] per robot, published on each robot's link key.
    drain_ticks > 0: when exploration ends, go on ticking (robots stop mapping: they stand, or
    drive home) until every robot reports nothing pending and is home if run.return_home asks
    (the merger's done says drained), or drain_ticks passed.
    no_return_m: how far the +inf (no-return) beams of the scans clear (Scan.no_return_m).
    join_limit_s: wall time every node has to report ready before tick 0, and a robot whose
    entry run.joins or run.faults plan has to ask for it.
    enter_body(index): a late joiner's body appears (Simulation.enter).
    scan_log: keeps every scan sent (sim.record_scans).
    """
    robots = list(run.robots)
    bus = node.bus
    entries = _Entries(
        robots, run.entry_ticks(config.tick_s), set(run.join_times()), node.bus.reply
    )
    inbox = _Inbox(
        keys, robots, _MergerRestart(run.merger_crash_time() is not None), entries, node.bad
    )
    node.on_message(keys.robots_all("cmd"), Command.decode, inbox.on_command)
    node.on_message(keys.done, Done.decode, inbox.on_done)
    if verdict_every:
        node.on_message(keys.verdict, Verdict.decode, inbox.on_verdict)
    node.on_query(keys.robots_all("enter"), inbox.on_enter)
    node.on_nodes(inbox.joined, inbox.left)
    node.ready()
    expected = entries.active | {"merger"} | ({"monitor"} if verdict_every else set())
    if not node.wait_until(lambda: expected <= inbox.alive, join_limit_s):
        raise RuntimeError(  # tick 0 starts when every node is ready
            f"sim: {', '.join(sorted(expected - inbox.alive))} never joined "
            f"within {join_limit_s:.0f} s (network.join_limit_s)"
        )
    log.info("sim: all %d nodes ready", len(expected))
    loop_start = time.monotonic()
    cmds, dones, verdicts = inbox.cmds, inbox.dones, inbox.verdicts
    merger_sent = {r: 0 for r in robots}
    unreachable = [0] * len(robots)
    end: _End | None = None  # set when exploration ended and the links drain

    def send_scans(at: int) -> None:
        """Cast and send tick at's scans, if it is a scan tick, to the robots in the run then
        (those entering at it too)."""
        for r in entries.entering(at):
            if r in entries.late and enter_body is not None:
                enter_body(robots.index(r))
            entries.active.add(r)
            log.info("sim: robot %s enters at tick %d", r, at)
        if at % config.scan_every_ticks:
            return
        for r, (ranges, odom) in zip(robots, scans(at), strict=True):
            if r not in entries.active:
                continue
            entries.odometry[r].append((at, odom))
            if scan_log is not None:
                scan_log.add(r, at, ranges, odom)
            scan = Scan(r, at, ranges, angle_min, angle_inc, max_range_m, odom, no_return_m)
            bus.publish(keys.robot(r, "scan"), scan.encode(), r, "scan")

    k = 0
    # The scans of the next tick are cast and sent as soon as the bodies have moved, while the
    # merger may still be handling the tick: its work overlaps the ray casting and the agents'
    # scan matching, and none of them needs the others (the agents step on the clock, which
    # waits for the merger).
    send_scans(0)
    while True:
        t = k * config.tick_s
        draining = end is not None
        if config.realtime:  # sim time k * tick_s starts no sooner than that much wall time
            time.sleep(max(0.0, loop_start + t - time.monotonic()))
        bus.publish(keys.clock, Clock(k, t, dict(merger_sent), drain=draining).encode())
        if link_states is not None:
            for idx, (up, distance) in enumerate(link_states(k)):
                unreachable[idx] += int(not up)
                bus.publish(
                    keys.robot(robots[idx], "link"),
                    LinkState(robots[idx], k, up, distance).encode(),
                )
        judged = (
            k - verdict_every if verdict_every and not draining and k % verdict_every == 0 else -1
        )
        inbox.k, inbox.judged = k, judged
        lost = _wait(node, inbox, inbox.commands_in, verdict_every)
        if lost:
            return _End(
                lost,
                k,
                time.monotonic() - loop_start,
                unreachable_ticks=unreachable,
                out_of_run_ticks=dict(entries.out_ticks),
            )
        have = cmds.pop(k)
        entries.count_out()
        move([(have[r].v_mps, have[r].w_radps) if r in have else (0.0, 0.0) for r in robots])
        entries.wait_for_planned(k + 1, join_limit_s, node.step)
        send_scans(k + 1)
        lost = _wait(node, inbox, inbox.done_in, verdict_every)
        if lost:
            return _End(
                lost,
                k,
                time.monotonic() - loop_start,
                unreachable_ticks=unreachable,
                out_of_run_ticks=dict(entries.out_ticks),
            )
        done = dones.pop(k)
        merger_sent.update({r: n for r, n in done.sent.items() if r in merger_sent})
        k += 1
        if draining:
            end.drain_ticks += 1
            end.drained = done.drained
            if end.drained or end.drain_ticks >= drain_ticks:
                break
            continue
        explored = done.explored and stop_on_explored
        covered = judged >= 0 and verdicts.pop(judged).stop
        end_reason = (
            "explored"
            if explored
            else "coverage"
            if covered
            else "max_sim_time"
            if k >= max_ticks
            else ""
        )
        if end_reason:
            end = _End(end_reason, k, 0.0)
            if not drain_ticks:
                break
    bus.publish(
        keys.clock, Clock(k, k * config.tick_s, dict(merger_sent), True, end.reason).encode()
    )
    end.loop_wall_s = time.monotonic() - loop_start
    end.unreachable_ticks = unreachable
    end.out_of_run_ticks = dict(entries.out_ticks)
    return end


@dataclass
class _MergerRestart:
    """A merger that run.faults crashes is started again: the sim waits for it to come back
    (once, for up to MERGER_RESTART_LIMIT_S), then takes the tick up where it was."""

    planned: bool
    deadline: float | None = None  # monotonic time it must be back by, once it went

    def went(self) -> None:
        if self.planned and self.deadline is None:
            self.deadline = time.monotonic() + MERGER_RESTART_LIMIT_S

    def back(self) -> None:
        self.planned, self.deadline = False, None  # a second crash ends the run

    def waited_for(self) -> bool:
        return self.deadline is not None and time.monotonic() < self.deadline


@dataclass
class _Inbox:
    """What the sim holds as the ticks go: the nodes alive, the commands by tick and robot,
    the merger's dones and the monitor's verdicts by tick; k is the tick under way and judged
    the tick whose verdict it waits for (-1: none). Its handlers take the node's messages."""

    keys: Keys
    robots: list[str]
    restart: _MergerRestart
    entries: _Entries
    bad: BadMessages
    k: int = 0
    judged: int = -1
    alive: set[str] = field(default_factory=set)
    cmds: dict[int, dict[str, Command]] = field(default_factory=dict)
    dones: dict[int, Done] = field(default_factory=dict)
    verdicts: dict[int, Verdict] = field(default_factory=dict)

    def commands_in(self) -> bool:
        """The command of tick k of every robot in the run now whose node is alive."""
        have = self.cmds.get(self.k, {})
        return all(r in have for r in self.entries.active if r in self.alive)

    def done_in(self) -> bool:
        """The merger's done of tick k, and the verdict waited for."""
        return self.k in self.dones and (self.judged < 0 or self.judged in self.verdicts)

    def on_command(self, c: Command, key: str) -> None:
        if c.robot not in self.robots or self.keys.robot(c.robot, "cmd") != key:
            raise DecodeError("wrong_robot", f"command of {c.robot} on {key}")
        self.cmds.setdefault(c.tick, {})[c.robot] = c

    def on_done(self, d: Done, _key: str) -> None:
        self.dones[d.tick] = d

    def on_verdict(self, v: Verdict, _key: str) -> None:
        self.verdicts[v.tick] = v

    def on_enter(self, ev) -> None:
        self.entries.answer(ev, self.k, self.keys)

    def joined(self, node_id: str) -> None:
        self.alive.add(node_id)
        if node_id == "merger" and self.restart.deadline is not None:
            self.restart.back()
            log.warning("sim: the merger is back at tick %d", self.k)

    def left(self, node_id: str) -> None:
        self.alive.discard(node_id)
        self.entries.active.discard(node_id)
        log.warning("sim: node %s left at tick %d", node_id, self.k)
        if node_id == "merger":
            self.restart.went()


def _wait(node: NodeRuntime, inbox: _Inbox, ready: Callable[[], bool], verdict_every: int) -> str:
    """Take events until ready() holds; returns "" or why the run cannot go on (a node it
    needs is gone)."""
    alive = inbox.alive
    while True:
        if "merger" not in alive and not inbox.restart.waited_for():
            return "merger_lost"
        if not any(r in alive for r in inbox.entries.active) and not inbox.entries.ahead(inbox.k):
            return "robots_lost"
        if verdict_every and "monitor" not in alive:
            return "monitor_lost"
        if ready():
            return ""
        node.step()


ODOMETRY_HELD = 1200  # scans' odometry readings held per robot (a resumed agent asks for one)


@dataclass
class _Entries:
    """Which robots are in the run at a tick, and how others enter it. A robot is in from
    tick 0, or from the tick the sim gives it when its agent asks to enter: the tick run.joins
    or run.faults plan (the sim waits for the ask then), else two ticks on (an agent that was
    dropped while frozen, or one started by hand). A robot whose node leaves is out until it
    enters again."""

    robots: list[str]
    planned: dict[str, list[int]]  # robot: entry ticks after tick 0 (run.entry_ticks)
    late: set[str]  # robots whose bodies appear at their first entry (run.joins)
    reply: Callable | None = None  # Bus.reply
    active: set[str] = field(default_factory=set)
    asked: dict[str, int] = field(default_factory=dict)  # robot: the entry tick it was given
    odometry: dict[str, deque] = field(default_factory=dict)  # robot: (tick, odometry)
    out_ticks: dict[str, int] = field(default_factory=dict)  # robot: ticks out of the run

    def __post_init__(self) -> None:
        self.active = set(self.robots) - self.late
        self.odometry = {r: deque(maxlen=ODOMETRY_HELD) for r in self.robots}
        self.out_ticks = {r: 0 for r in self.robots}

    def count_out(self) -> None:
        """A tick's move: count it for each robot out of the run."""
        for r in self.robots:
            self.out_ticks[r] += int(r not in self.active)

    def ahead(self, k: int) -> bool:
        """Whether a robot is yet to enter after tick k."""
        return any(t > k for ticks in self.planned.values() for t in ticks) or any(
            t > k for t in self.asked.values()
        )

    def entering(self, k: int) -> list[str]:
        """The robots that enter at tick k (they were given it)."""
        out = [r for r, t in self.asked.items() if t == k]
        for r in out:
            del self.asked[r]
        return out

    def wait_for_planned(self, k: int, limit_s: float, take_event: Callable[[], None]) -> None:
        """Before tick k's scans: wait until each robot planned to enter at k has asked (up
        to limit_s of wall time; one that does not is left out, as a robot that never came)."""
        due = [r for r, ticks in self.planned.items() if k in ticks]
        deadline = time.monotonic() + limit_s
        while any(self.asked.get(r) != k for r in due):
            if time.monotonic() > deadline:
                missing = [r for r in due if self.asked.get(r) != k]
                log.warning("sim: %s did not ask to enter at tick %d", ", ".join(missing), k)
                return
            take_event()

    def answer(self, ev, k: int, keys: Keys) -> None:
        """Answer an entry query, asked while tick k is under way (DecodeError: a bad one)."""
        ask = EntryAsk.decode(ev.payload)
        if ask.robot not in self.robots or keys.robot(ask.robot, "enter") != ev.key:
            raise DecodeError("wrong_robot", f"entry of {ask.robot} asked on {ev.key}")
        r = ask.robot
        planned = [t for t in self.planned.get(r, []) if t > k]
        at = min(planned) if planned else k + 2
        self.active.discard(r)  # not waited for until it enters
        self.asked[r] = at
        if planned:
            self.planned[r] = [t for t in self.planned[r] if t != at]
            self.planned[r].append(at)  # waited for at that tick (wait_for_planned)
        odom = None
        if ask.pose_tick >= 0:
            held = [o for t, o in self.odometry[r] if t <= ask.pose_tick]
            odom = tuple(map(float, held[-1])) if held else None
        self.reply(ev.query, [Entry(r, at, odom).encode()], r, "entry")
        log.info("sim: robot %s asked to enter at tick %d: it enters at tick %d", r, k, at)


def _write_outputs(
    out: Path, sim: Simulation, run: RunSettings, end: _End, bad: BadMessages
) -> None:
    """Truth map, true trajectories and the sim's own facts for the orchestrator."""
    (out / "nodes").mkdir(parents=True, exist_ok=True)
    truth = sim.world.truth
    classes = np.where(truth.occupied, OCCUPIED, FREE).astype(np.uint8)
    write_ros_map(
        out / "truth.yaml",
        classes,
        truth.resolution_m,
        (truth.i0 * truth.resolution_m, truth.j0 * truth.resolution_m),
    )
    np.savez_compressed(
        out / "nodes" / "trajectories.npz",
        **{r: np.asarray(sim.trajectory[k]) for k, r in enumerate(run.robots)},
    )
    tick_s = sim.config.tick_s
    facts = {
        "end_reason": end.reason,
        "ticks": end.ticks,
        "sim_time_s": end.ticks * tick_s,
        "loop_wall_s": end.loop_wall_s,
        "drain_time_s": round(end.drain_ticks * tick_s, 6),
        "drained": end.drained,
        "unreachable_ticks": dict(zip(run.robots, end.unreachable_ticks, strict=True)),
        "out_of_run_ticks": end.out_of_run_ticks,
        "collisions": dict(zip(run.robots, sim.collisions, strict=True)),
        "bad_messages": dict(bad.by_reason),
        "wall_rectangles": sim.scene.n_rectangles,
        "cpu_s": time.process_time(),
    }
    (out / "nodes" / "sim.json").write_text(json.dumps(facts, indent=1))
