"""Run-level settings every node shares (run id, hub, robots, starts) and the strict loader of
config tables into frozen dataclasses (unknown keys rejected, with the key named)."""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass
from typing import Any, TypeVar

from fleetmap.transport.encodings import DEFAULT_ENCODING, ENCODINGS
from fleetmap.transport.keys import check_id

T = TypeVar("T")
# Node ids besides the robots' (liveliness, user and certificate names, faults).
SIM, MERGER, MONITOR = "sim", "merger", "monitor"
OPERATOR = "operator"  # pauses and resumes exploration (fleetmap pause / resume)


MAX_ROBOTS = 1000
# ROS 2 distributions whose rmw_zenoh wire fleetmap speaks (transport.ros2): "jazzy" for Jazzy
# 0.2.4 and later, Kilted and Rolling (33-byte attachment, type hashes); "humble" (label/value
# attachment, no type hashes).
ROS2_DISTROS = ("jazzy", "humble")
MAX_ROS2_DOMAIN = 232


def robot_names(count: int, where: str = "run.robots") -> list[str]:
    """ "r0".."r(count-1)": the robots of a run given by number."""
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_ROBOTS:
        raise ValueError(f"{where}: a number of robots must be 1..{MAX_ROBOTS}, got {count!r}")
    return [f"r{k}" for k in range(count)]


def fleet_nodes(robots: tuple[str, ...] | list[str]) -> list[str]:
    """Every node id of a run: sim, merger, monitor, the operator, then its robots."""
    return [SIM, MERGER, MONITOR, OPERATOR, *robots]


@dataclass(frozen=True)
class RunSettings:
    """Facts of one run that sim, agents and merger all need."""

    # Keys a TOML table may give in another form: robots = 3 means three robots r0, r1, r2.
    TOML_FORMS: typing.ClassVar[dict[str, Any]] = {
        "robots": lambda v: robot_names(v) if isinstance(v, int) and not isinstance(v, bool) else v
    }

    run_id: str = "run"  # the run's id in every key (robots on other hosts join by it)
    # Zenoh endpoint of the run's router (fleetmap run picks a free port)
    hub: str = "tcp/127.0.0.1:7447"
    # robot ids; an integer N means N robots r0..r(N-1)
    robots: tuple[str, ...] = ("r0", "r1", "r2")
    seed: int = 0  # seeds the world, the starts, the noise and the links
    starts: tuple[tuple[float, float, float], ...] = ()  # world frame (x [m], y [m], yaw [rad])
    known_starts: bool = True  # false: the merger aligns the robots' maps (unknown starts)
    start_layout: str = "depot"  # without starts: "depot" (together) or "spread" (apart)
    stop_at_coverage: float = 0.0  # end when the monitor scores this coverage (0: off)
    cell_model: str = "logodds"  # "logodds", "himm" or "counting" (gridmap.cells)
    encoding: str = DEFAULT_ENCODING  # how maps go on the wire (transport.encodings)
    # Injected faults, "NODE@SECONDS": that robot's agent, or the merger ("merger@60"), crashes
    # at that sim time. A crashed merger is started again and rebuilds every layer from the
    # agents' snapshots. "ROBOT@SECONDS+DOWN": the agent is started again DOWN seconds later
    # and resumes from the merger's copy of its map.
    faults: tuple[str, ...] = ()
    # Robots that join late, "ROBOT@SECONDS": its body appears at its start and its agent
    # enters at that sim time (the sim waits for it then, network.join_limit_s).
    joins: tuple[str, ...] = ()
    out_dir: str = "out"  # folder the run's outputs go to
    # When exploration ends the robots drive back to their starts, and the run ends once every
    # one is home (or cannot get there), within link.drain_s
    return_home: bool = False
    # Zenoh endpoint of a ROS 2 system's router (rmw_zenohd) the merger publishes its ROS 2
    # topics to (the maps, poses, paths, frames and markers); "": none (docs/ros2.md)
    ros2_router: str = ""
    ros2_domain: int = 0  # ROS_DOMAIN_ID of those topics
    ros2_distro: str = "jazzy"  # "jazzy" (Jazzy 0.2.4 and later) or "humble": the wire format
    # Write OUT/run.mcap at the end: a ROS 2 bag of the run, of the distribution above (its
    # maps, scans, odometry, poses, frames and markers; docs/ros2.md)
    record_mcap: bool = False

    def __post_init__(self) -> None:
        check_id(self.run_id, "run.run_id")
        if not self.robots:
            raise ValueError("run.robots: a run needs at least one robot")
        for robot in self.robots:
            check_id(robot, "run.robots: a robot id")
        if len(set(self.robots)) != len(self.robots):
            twice = sorted({r for r in self.robots if self.robots.count(r) > 1})
            raise ValueError(f"run.robots: {', '.join(twice)} named more than once")
        if {SIM, MERGER, MONITOR, OPERATOR} & set(self.robots):
            raise ValueError(
                "run.robots: sim, merger, monitor and operator are node ids, not robots"
            )
        if not 0.0 <= self.stop_at_coverage <= 1.0:
            raise ValueError(f"run.stop_at_coverage must be in 0..1, got {self.stop_at_coverage}")
        if self.encoding not in ENCODINGS:
            raise ValueError(
                f"run.encoding must be one of {', '.join(ENCODINGS)}, got {self.encoding!r}"
            )
        if self.ros2_distro not in ROS2_DISTROS:
            raise ValueError(
                f"run.ros2_distro must be one of {', '.join(ROS2_DISTROS)}, "
                f"got {self.ros2_distro!r}"
            )
        if not 0 <= self.ros2_domain <= MAX_ROS2_DOMAIN:
            raise ValueError(
                f"run.ros2_domain must be 0..{MAX_ROS2_DOMAIN}, got {self.ros2_domain}"
            )
        if self.ros2_router and "/" not in self.ros2_router:
            raise ValueError(
                f"run.ros2_router must be a Zenoh endpoint like tcp/127.0.0.1:7447, "
                f"got {self.ros2_router!r}"
            )
        self._faults()  # names a malformed fault
        self.join_times()  # ... or join
        if MERGER in self._faults() and ENCODINGS[self.encoding].cells == "scans":
            raise ValueError(
                "run.faults: a merger restart rebuilds layers from map "
                f"snapshots, and the {self.encoding!r} encoding sends no maps"
            )

    def crash_times(self) -> dict[str, float]:
        """{robot: sim time [s] its agent crashes at} from run.faults."""
        return {n: t for n, (t, _) in self._faults().items() if n != MERGER}

    def return_times(self) -> dict[str, float]:
        """{robot: sim time [s] its crashed agent is back at} from run.faults (ROBOT@T+DOWN)."""
        return {n: t + down for n, (t, down) in self._faults().items() if down is not None}

    def merger_crash_time(self) -> float | None:
        """Sim time [s] the merger crashes at (then restarts), or None."""
        fault = self._faults().get(MERGER)
        return None if fault is None else fault[0]

    def join_times(self) -> dict[str, float]:
        """{robot: sim time [s] it joins the run at} from run.joins."""
        out: dict[str, float] = {}
        for join in self.joins:
            robot, at, seconds = join.partition("@")
            t = _seconds(seconds) if at else math.nan
            if not (math.isfinite(t) and t > 0):
                raise ValueError(f"run.joins: {join!r} must be ROBOT@SECONDS, e.g. r3@120")
            if robot not in self.robots:
                raise ValueError(
                    f"run.joins: {join!r} names no robot of the run ({', '.join(self.robots)})"
                )
            if robot in out:
                raise ValueError(f"run.joins: {robot} joins twice")
            crash = self.crash_times().get(robot)
            if crash is not None and crash <= t:
                raise ValueError(f"run.joins: {robot} joins at {t:g} s, after it crashes")
            out[robot] = t
        if len(out) == len(self.robots):
            raise ValueError("run.joins: every robot joins late; one at least starts the run")
        return out

    def entry_ticks(self, tick_s: float) -> dict[str, list[int]]:
        """{robot: ticks it enters the run at after tick 0}: a late join, a return after a
        crash."""
        out: dict[str, list[int]] = {}
        for times in (self.join_times(), self.return_times()):
            for robot, t in times.items():
                out.setdefault(robot, []).append(crash_tick(t, tick_s))
        return out

    def _faults(self) -> dict[str, tuple[float, float | None]]:
        """{node: (crash time [s], time down [s] before it is back, or None)}."""
        out: dict[str, tuple[float, float | None]] = {}
        for fault in self.faults:
            node, at, when = fault.partition("@")
            seconds, plus, down_s = when.partition("+")
            t = _seconds(seconds) if at else math.nan
            down = _seconds(down_s) if plus else None
            if not (math.isfinite(t) and t >= 0) or (
                down is not None and not (math.isfinite(down) and down > 0)
            ):
                raise ValueError(
                    f"run.faults: {fault!r} must be NODE@SECONDS or ROBOT@SECONDS+DOWN, "
                    "e.g. r1@60, merger@60 or r1@60+30"
                )
            if node not in self.robots and node != MERGER:
                raise ValueError(
                    f"run.faults: {fault!r} names neither the merger nor a robot "
                    f"of the run ({', '.join(self.robots)})"
                )
            if node == MERGER and down is not None:
                raise ValueError(
                    f"run.faults: {fault!r}: a crashed merger is started again at once"
                )
            if node in out:
                raise ValueError(f"run.faults: {node} crashes twice")
            out[node] = (t, down)
        return out


def _seconds(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def crash_tick(seconds: float, tick_s: float) -> int:
    """The first tick at or after sim time seconds (a crash happens as that tick begins)."""
    return math.ceil(round(seconds / tick_s, 9))


def from_table(cls: type[T], table: dict[str, Any], where: str) -> T:
    """Build dataclass cls from a TOML table, converting lists to tuples and checking types.

    Raises ValueError naming where.key for unknown keys and values of the wrong type.
    """
    if not isinstance(table, dict):
        raise ValueError(f"[{where}] must be a table, got {type(table).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _type_hints(cls)
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            raise ValueError(f"unknown key '{where}.{key}' (known: {', '.join(sorted(fields))})")
        form = getattr(cls, "TOML_FORMS", {}).get(key)
        kwargs[key] = _convert(form(value) if form else value, hints[key], f"{where}.{key}")
    return cls(**kwargs)


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """cls's field types, evaluated once per class: the annotations are strings (postponed
    evaluation) and evaluating them is most of the cost of a configuration."""
    return typing.get_type_hints(cls)


def _convert(value: Any, hint: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(hint):
            if arg is type(None) and value is None:
                return None
            try:
                return _convert(value, arg, name)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(f"{name}: {value!r} matches none of {hint}")
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{name} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{name}[{k}]") for k, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{name} must have {len(args)} items, got {len(value)}")
        return tuple(
            _convert(v, a, f"{name}[{k}]") for k, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r}")
        return value
    raise ValueError(f"{name}: unsupported type {hint}")


def to_table(obj: Any) -> dict[str, Any]:
    """A dataclass as a plain dict of TOML-able values (tuples become lists)."""

    def plain(v):
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def dump_toml(tables: dict[str, dict[str, Any]]) -> str:
    """Write tables of scalars and (nested) lists as TOML."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if v is None:
            raise ValueError("TOML has no null")
        raise ValueError(f"cannot write {type(v).__name__} as TOML")

    lines = []
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {value(v)}" for k, v in table.items() if v is not None]
        lines.append("")
    return "\n".join(lines)
