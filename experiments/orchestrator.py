"""Running one experiment: start the sim, the merger and one process per robot over Zenoh on
loopback, monitor the global map on the sim's clock, then write every output of the run."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import fleetmap
from fleetmap.experiments.bag import BAG_FILE, MapStreamLog, write_bag
from fleetmap.experiments.config import RunConfig, write_config
from fleetmap.experiments.data import resolve_world
from fleetmap.experiments.environment import environment_record
from fleetmap.experiments.launcher import Launcher, Node, kill_node, make_launcher
from fleetmap.experiments.monitor import Monitor
from fleetmap.experiments.outputs import write_outputs
from fleetmap.experiments.recorder import Recorder, check_mode
from fleetmap.gridmap.scoring import reachable_area
from fleetmap.sim.motion import check_starts
from fleetmap.sim.worlds import World, depot_starts, load_world, spread_starts
from fleetmap.transport.accounting import BadMessages
from fleetmap.transport.bus import Bus, free_tcp_port
from fleetmap.transport.keys import Keys
from fleetmap.transport.messages import Clock, MapUpdate, Verdict
from fleetmap.transport.network import write_credentials
from fleetmap.transport.runtime import NodeRuntime
from fleetmap.transport.settings import MERGER, MONITOR, SIM, fleet_nodes

log = logging.getLogger(__name__)
SHUTDOWN_GRACE_S = 60.0
CRASHED_MERGER = "merger-crashed"  # the merger's first process, once run.faults crashed it
STARTUP_LIMIT_S = 60.0
MAP_TAIL_LIMIT_S = 10.0


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    metrics: dict

    @property
    def map_yaml(self) -> Path:
        return self.out_dir / "map.yaml"

    @property
    def metrics_json(self) -> Path:
        return self.out_dir / "metrics.json"


def resolve(config: RunConfig, world: World) -> RunConfig:
    """Fill in what the run decides: start poses (seeded layout in world), hub port, run id."""
    run = config.run
    layouts = {"depot": depot_starts, "spread": spread_starts}
    if run.start_layout not in layouts:
        raise ValueError(f"run.start_layout must be depot or spread, got {run.start_layout!r}")
    starts = run.starts or tuple(
        layouts[run.start_layout](world.truth, len(run.robots), run.seed, config.sim.robot_radius_m)
    )
    if len(starts) != len(run.robots):
        raise ValueError(f"{len(run.robots)} robots but {len(starts)} start poses")
    check_starts(world.truth, [tuple(s) for s in starts], config.sim.robot_radius_m)
    if config.network.router:  # nodes elsewhere join by this run id; no hub of its own
        return config.replace(run={"starts": [list(s) for s in starts]})
    port = free_tcp_port()
    run_id = f"{run.run_id}-{os.getpid()}-{port}"
    return config.replace(
        run={"starts": [list(s) for s in starts], "run_id": run_id, "hub": f"tcp/127.0.0.1:{port}"}
    )


def with_run_secret(config: RunConfig, out: Path) -> RunConfig:
    """Where network.credentials is "auto", make the run's own: a password for every node in
    OUT/secrets/credentials (mode 0600), so nothing else on the host can join the run."""
    if config.network.credentials != "auto":
        return config
    path = write_credentials(
        out.resolve() / "secrets" / "credentials", fleet_nodes(config.run.robots)
    )
    return config.replace(network={"credentials": str(path)})


def local_robots(config: RunConfig, only: tuple[str, ...] | None) -> tuple[str, ...]:
    """The robots whose agents this host starts: all, or those only names (with the sim and
    the merger, which stay with the orchestrator; the other agents join through
    network.router from their own hosts)."""
    if only is None:
        return config.run.robots
    unknown = set(only) - {SIM, MERGER, *config.run.robots}
    if unknown:
        raise ValueError(
            f"--only: {', '.join(sorted(unknown))} is neither sim, merger nor a "
            f"robot of the run ({', '.join(config.run.robots)})"
        )
    if not {SIM, MERGER} <= set(only):
        raise ValueError("--only must name sim and merger: they run beside the orchestrator")
    if not config.network.router and set(config.run.robots) - set(only):
        raise ValueError(
            "--only leaves robots to other hosts, which need network.router "
            "(--router ENDPOINT) to reach this run"
        )
    return tuple(r for r in config.run.robots if r in only)


def run_experiment(
    config: RunConfig,
    progress: bool = False,
    rerun: str = "off",
    only: tuple[str, ...] | None = None,
) -> RunResult:
    """Run one experiment to its end and write its outputs into config.run.out_dir; rerun
    "save" also records it to OUT/recording.rrd, "spawn", "connect [ADDRESS]" and "serve"
    stream it to a viewer (experiments.recorder);
    only: the nodes this host starts (local_robots), None for all."""
    check_mode(rerun)
    robots_here = local_robots(config, only)
    config = config.replace(sim={"world": resolve_world(config.sim.world)})
    if config.run.record_mcap or rerun != "off":  # a bag and a recording show the scans
        config = config.replace(sim={"record_scans": True})
    world = load_world(
        config.sim.world, config.run.seed, config.sim.world_size_m, config.sim.resolution_m
    )
    config = resolve(config, world)
    out = Path(config.run.out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    config = with_run_secret(config, out)
    config_path = out / "config.toml"
    write_config(config, config_path)
    (out / "environment.json").write_text(json.dumps(environment_record(), indent=1) + "\n")
    starts_xy = [(s[0], s[1]) for s in config.run.starts]
    reachable = reachable_area(world.truth, starts_xy, config.sim.robot_radius_m)
    # Known starts: the global frame is the world frame; else the first robot's start frame.
    T_world_global = (0.0, 0.0, 0.0) if config.run.known_starts else tuple(config.run.starts[0])
    monitor = Monitor(config.merger.resolution_m, world.truth, reachable, T_world_global)
    recorder = (
        None
        if rerun == "off"
        else Recorder(rerun, out, world.truth, config.run.run_id, config.sim.robot_radius_m)
    )
    map_log = MapStreamLog(out / "nodes") if config.run.record_mcap else None
    try:
        t_start = time.monotonic()
        run_nodes(
            config,
            config_path,
            out,
            monitor,
            progress,
            recorder=recorder,
            robots_here=robots_here,
            map_log=map_log,
        )
        wall_s = time.monotonic() - t_start
        metrics = write_outputs(out, config, world, monitor, T_world_global, wall_s)
        if map_log is not None:
            map_log.close()
            write_bag(out, out / BAG_FILE, config.run.ros2_distro)
        if recorder is not None:
            recorder.finish(out, T_world_global, config.sim.tick_s, config.run.known_starts)
            recorder = None
    finally:
        if recorder is not None:  # the run failed: keep what was recorded
            recorder.close()
        if map_log is not None:
            map_log.close()
    return RunResult(out, metrics)


def run_nodes(
    config: RunConfig,
    config_path: Path,
    out: Path,
    monitor: Monitor | None,
    progress: bool,
    end_s: float | None = None,
    recorder: Recorder | None = None,
    robots_here: tuple[str, ...] | None = None,
    map_log: MapStreamLog | None = None,
) -> None:
    """Start sim, merger and agents (those of robots_here; None: all), follow the run until
    the sim ends, then stop them all. Without a monitor (no truth: a replayed log) the
    progress line shows the sim time of the merger's map stream against end_s."""
    launcher = make_launcher(
        PYTHON_ARGV, fleetmap_env(NUMBA_NUM_THREADS="1", PYTHONUNBUFFERED="1"), out / "logs"
    )
    procs: dict[str, Node] = {}
    # The map updates are changes since the last: a monitor that follows them needs them all.
    watched = ["--monitored"] if _follows_maps(monitor, progress, recorder) else []
    try:
        # All at once: the others connect to the sim's hub when it listens
        # (transport.network.CONNECT_RETRY).
        procs["sim"] = _spawn(launcher, "sim", config_path, out)
        procs["merger"] = _spawn(launcher, "merger", config_path, out, watched, name="merger")
        for r in config.run.robots if robots_here is None else robots_here:
            procs[r] = _spawn(launcher, "agent", config_path, out, ["--id", r])
        if not config.network.router:
            _wait_for_port(config.run.hub, procs["sim"])
        # Nodes whose SIGKILL is no failure: the merger's first process if run.faults crashes
        # it, and every agent (a robot lost, planned or not: the run goes on without it).
        may_die = (
            set(config.run.robots)
            | {CRASHED_MERGER}
            | {f"{r}-crashed" for r in config.run.return_times()}
        )
        # Nodes run.faults crashes and that are started again: (name of the crashed process,
        # how to start it again).
        restarts: dict[str, tuple[str, Callable[[], Node]]] = {}
        if config.run.merger_crash_time() is not None:
            restarts["merger"] = (
                CRASHED_MERGER,
                lambda: _spawn(
                    launcher,
                    "merger",
                    config_path,
                    out,
                    ["--restart", *watched],
                    "merger-restarted",
                ),
            )
        for r in config.run.return_times():
            if r in procs:
                restarts[r] = (f"{r}-crashed", _agent_restart(launcher, config_path, out, r))
        _monitor_until_sim_exits(
            config, monitor, procs, progress, may_die, end_s, recorder, restarts, map_log
        )
        _wait_all(procs, SHUTDOWN_GRACE_S, may_die)
    finally:
        _kill_all(procs)
        launcher.close()


# The folder this process imported the fleetmap package from (site-packages, or the checkout
# of an editable install or of PYTHONPATH): the one that holds fleetmap/, so that children
# import fleetmap.agents from there and never a top-level `agents`.
FLEETMAP_ROOT = str(Path(fleetmap.__file__).resolve().parent.parent)


# The interpreter of child processes. -P keeps the working directory off their path: a node
# started from a checkout's root would otherwise import that source tree (a numba cache not the
# one warmed here, and maybe not the installed code).
PYTHON_ARGV = [sys.executable, "-P"]


def fleetmap_command(*args: str) -> list[str]:
    """`python -m fleetmap ARGS` for a child process."""
    return [*PYTHON_ARGV, "-m", "fleetmap", *args]


def fleetmap_env(**extra: str) -> dict[str, str]:
    """The environment of a child process: this one's, with fleetmap found where this process
    found it, plus extra."""
    path = os.pathsep.join(filter(None, [FLEETMAP_ROOT, os.environ.get("PYTHONPATH")]))
    return dict(os.environ, PYTHONPATH=path, **extra)


def _spawn(
    launcher: Launcher,
    role: str,
    config_path: Path,
    out: Path,
    extra: list[str] | None = None,
    name: str | None = None,
) -> Node:
    """Start a node; its output goes to OUT/logs/<name>.log (name: its robot id, or role)."""
    name = name or (extra[-1] if extra else role)
    return launcher.start(
        [role, "--config", str(config_path), *(extra or [])], out / "logs" / f"{name}.log"
    )


def _agent_restart(launcher: Launcher, config_path: Path, out: Path, robot: str):
    """How to start robot's agent again after its crash (it resumes from the merger)."""
    return lambda: _spawn(
        launcher, "agent", config_path, out, ["--id", robot, "--resume"], f"{robot}-restarted"
    )


def _follows_maps(monitor: Monitor | None, progress: bool, recorder: Recorder | None) -> bool:
    """Whether the orchestrator reads the merger's map stream: to score it against the truth,
    to show progress, or to record it."""
    return monitor is not None or progress or recorder is not None


def _wait_for_port(hub: str, proc: Node) -> None:
    host, port = hub.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + STARTUP_LIMIT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(
                f"the sim exited with code {proc.returncode} before listening; see {proc.log_path}"
            )
        with socket.socket() as s:
            if s.connect_ex((host, int(port))) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"the sim did not listen on {hub} within {STARTUP_LIMIT_S} s")


def _monitor_until_sim_exits(
    config: RunConfig,
    monitor: Monitor | None,
    procs: dict[str, Node],
    progress: bool,
    may_die: set[str],
    end_s: float | None = None,
    recorder: Recorder | None = None,
    restarts: dict[str, tuple[str, Callable[[], Node]]] | None = None,
    map_log: MapStreamLog | None = None,
) -> None:
    """Follow the run until the sim exits and the map stream is read out; restarts: nodes
    run.faults crashes that are started again, {name: (the crashed process's name, start)};
    map_log: keeps every map update (run.record_mcap)."""
    keys = Keys(config.run.run_id)
    node = NodeRuntime(
        Bus(keys, MONITOR, config.run.hub, network=config.network), BadMessages(MONITOR)
    )
    stop_at = config.run.stop_at_coverage
    if stop_at > 0 and monitor is None:
        raise ValueError("run.stop_at_coverage needs a monitor (a simulated world's truth)")
    follower = _MapFollower(
        node,
        keys,
        monitor,
        recorder,
        _MapStream(config.merger.map_every_ticks(config.sim.tick_s)),
        config.sim.tick_s,
        stop_at,
        progress,
        end_s,
        map_log,
    )
    try:
        if _follows_maps(monitor, progress, recorder):
            node.on_message(keys.map, MapUpdate.decode, follower.on_map)
            node.on_message(keys.clock, Clock.decode, follower.on_clock)  # its end: the last map
        if stop_at > 0:  # the sim waits for the monitor's verdicts (and for it to be ready)
            node.ready()
        lost: set[str] = set()
        while procs["sim"].poll() is None or not follower.stream.read_out(procs["merger"]):
            for name, (crashed, start_again) in (restarts or {}).items():
                if crashed not in procs and procs[name].poll() == -signal.SIGKILL:
                    procs[crashed] = procs[name]  # the crash run.faults asked for
                    procs[name] = start_again()
                    log.info("%s crashed as asked; started it again", name)
            for name, p in procs.items():
                if p.poll() is None:
                    continue
                if not _exited_well(name, p.returncode, may_die):
                    raise RuntimeError(
                        f"node {name} exited with code {p.returncode}; see {p.log_path}"
                    )
                if p.returncode != 0 and name in config.run.robots and name not in lost:
                    lost.add(name)
                    log.warning(
                        "node %s ended with code %d: a lost robot, the run goes on (see %s)",
                        name,
                        p.returncode,
                        p.log_path,
                    )
            node.step(poll_s=0.2)
        if progress:
            print()
        _wait_for_remote_robots(node.bus, set(config.run.robots) - set(procs))
        if procs["sim"].returncode != 0:
            raise RuntimeError(
                f"the sim exited with code {procs['sim'].returncode}; see {procs['sim'].log_path}"
            )
    finally:
        node.close()


@dataclass
class _MapFollower:
    """The monitor's handlers: each map update of the merger scored against the truth (a
    timeline row a second), recorded, shown as progress, and judged against
    run.stop_at_coverage; a replay (no monitor) only records it and shows its sim time."""

    node: NodeRuntime
    keys: Keys
    monitor: Monitor | None
    recorder: Recorder | None
    stream: _MapStream
    tick_s: float
    stop_at: float
    progress: bool
    end_s: float | None
    map_log: MapStreamLog | None = None
    last_print: float = 0.0

    def on_clock(self, clock: Clock, _key: str) -> None:
        if clock.end:
            self.stream.ends_after(clock.tick)

    def on_map(self, update: MapUpdate, _key: str) -> None:
        self.stream.handled = max(self.stream.handled, update.tick)
        if self.map_log is not None:
            self.map_log.add(update)
        if self.monitor is None:  # a replay: its recording, and its sim time as progress
            if self.recorder is not None:
                self.recorder.on_map_update(update, self.tick_s)
            if self.progress:
                of = f" of {self.end_s:.1f} s" if self.end_s else ""
                print(f"\rsim {update.tick * self.tick_s:7.1f} s{of}", end="", flush=True)
            return
        self.monitor.apply(update)
        row = self.monitor.record(update.tick * self.tick_s, self.tick_s)
        if self.recorder is not None:
            self.recorder.on_second(row["t_s"], self.monitor.last_classes, row)
        if self.stop_at > 0:
            self.node.bus.publish(
                self.keys.verdict,
                Verdict(update.tick, row["coverage"], row["coverage"] >= self.stop_at).encode(),
            )
        if self.progress and time.monotonic() - self.last_print > 1.0:
            self.last_print = time.monotonic()
            print(
                f"\rsim {row['t_s']:7.1f} s  coverage {row['coverage']:6.1%}  "
                f"fleet {(row['bytes_up'] + row['bytes_down']) / 1000:9.1f} kB  "
                f"{row['states']}",
                end="",
                flush=True,
            )


@dataclass
class _MapStream:
    """How far the monitor has read the merger's map stream (one update every map_every
    ticks). The sim exits soon after its last tick, when the merger's last map updates may
    still be in flight or in the monitor's inbox: the monitor reads on until it has handled
    the last one (else the last timeline row can be lost, and with it, say, the time to 90 %
    coverage: seen once in CI, in one of two twin runs)."""

    map_every: int
    handled: int = -1  # tick of the newest update handled
    last: int | None = None  # tick of the last update the merger published, once known
    tail_deadline: float | None = None

    def ends_after(self, ticks: int) -> None:
        """The sim's end clock: ticks 0 .. ticks - 1 were done, the merger's map update of
        each multiple of map_every among them published before the tick's done."""
        self.last = (ticks - 1) // self.map_every * self.map_every

    def read_out(self, merger: Node) -> bool:
        """Nothing more to wait for: no end clock came (the run broke off), the last update
        is handled, or the merger exited MAP_TAIL_LIMIT_S ago without it (one lost in a merger
        crash late in the run)."""
        if self.last is None or self.handled >= self.last:
            return True
        if merger.poll() is None:
            return False
        if self.tail_deadline is None:
            self.tail_deadline = time.monotonic() + MAP_TAIL_LIMIT_S
        if time.monotonic() < self.tail_deadline:
            return False
        log.warning(
            "monitor: the map update of tick %d never came (last handled: %d)",
            self.last,
            self.handled,
        )
        return True


def _exited_well(name: str, returncode: int, may_die: set[str]) -> bool:
    """Exit code 0; the SIGKILL of a merger that run.faults crashes; or any end of an agent
    (a robot lost, planned or not: the run goes on without it)."""
    if returncode == 0:
        return True
    if name == CRASHED_MERGER:
        return returncode == -signal.SIGKILL
    return name in may_die


def _wait_for_remote_robots(bus: Bus, remote: set[str]) -> None:
    """Wait until the agents on other hosts have written their outputs and left (their
    liveliness tokens go after their outputs are written), at most SHUTDOWN_GRACE_S."""
    deadline = time.monotonic() + SHUTDOWN_GRACE_S
    while remote:
        still = remote & bus.alive_nodes()
        if not still:
            return
        if time.monotonic() > deadline:
            log.warning(
                "robots %s on other hosts did not leave within %.0f s of the end",
                ", ".join(sorted(still)),
                SHUTDOWN_GRACE_S,
            )
            return
        time.sleep(0.2)


def _wait_all(procs: dict[str, Node], limit_s: float, may_die: set[str]) -> None:
    deadline = time.monotonic() + limit_s
    for name, p in procs.items():
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired as e:
            raise RuntimeError(f"node {name} did not finish within {limit_s} s of the end") from e
        if not _exited_well(name, p.returncode, may_die):
            raise RuntimeError(f"node {name} exited with code {p.returncode}; see {p.log_path}")


def _kill_all(procs: dict[str, Node]) -> None:
    for p in procs.values():
        if p.poll() is None:
            kill_node(p.pid)
            p.wait()
