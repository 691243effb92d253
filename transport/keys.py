"""Every key expression of a run (docs/concepts.md: The wire). No other module builds keys."""

from __future__ import annotations

import re

_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

# Robot keys whose payloads count as fleet bandwidth, by direction (docs/concepts.md:
# Fleet bandwidth).
FLEET_UP = ("delta", "fscan", "pose", "status", "snapshot")  # agent -> merger
# merger -> agent (a query has no payload); "resume": the merger's copy of a robot's map for
# its restarted agent.
FLEET_DOWN = ("goal", "ack", "snapshot_query", "resume")

# The robot channels each role puts on and subscribes to; the router's access rules
# (transport.network) are made from the same lists.
ROBOT_SENDS = ("delta", "fscan", "pose", "status", "tick", "cmd")  # an agent, its own only
ROBOT_HEARS = ("scan", "goal", "ack", "link")  # an agent, its own only
MERGER_HEARS = ("delta", "fscan", "pose", "status", "tick", "link")  # every robot's
# What an agent entering the run asks, of its own keys: the sim for its entry tick ("enter"),
# the merger for its copy of the robot's map ("resume").
ROBOT_ASKS = ("enter", "resume")


def check_id(name: str, what: str = "id") -> str:
    if not isinstance(name, str) or not _ID.match(name):
        raise ValueError(f"{what} must be 1-64 of [A-Za-z0-9_-], got {name!r}")
    return name


class Keys:
    """Key expressions of one run id."""

    def __init__(self, run_id: str):
        self.run = check_id(run_id, "run id")
        self.root = f"fleetmap/{self.run}"

    @property
    def clock(self) -> str:
        return f"{self.root}/clock"

    @property
    def world(self) -> str:
        return f"{self.root}/world"

    @property
    def config(self) -> str:
        """The run's resolved configuration (TOML text), served by the sim."""
        return f"{self.root}/config"

    @property
    def done(self) -> str:
        return f"{self.root}/merger/done"

    @property
    def map(self) -> str:
        return f"{self.root}/merger/map"

    @property
    def control(self) -> str:
        """Pause and resume of exploration, from an operator (fleetmap pause / resume)."""
        return f"{self.root}/control"

    @property
    def verdict(self) -> str:
        return f"{self.root}/monitor/verdict"

    def robot(self, robot_id: str, channel: str) -> str:
        """fleetmap/<run>/robot/<id>/<channel>; channel one of scan, cmd, delta, fscan, pose,
        status, tick, link, goal, ack, snapshot, enter, resume."""
        return f"{self.root}/robot/{check_id(robot_id, 'robot id')}/{channel}"

    def robots_all(self, channel: str) -> str:
        return f"{self.root}/robot/*/{channel}"

    def alive(self, node_id: str) -> str:
        return f"{self.root}/alive/{check_id(node_id, 'node id')}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/*"

    def split_robot_key(self, key: str) -> tuple[str, str]:
        """(robot id, channel) of a robot key of this run; ValueError otherwise."""
        parts = key.split("/")
        if len(parts) != 5 or parts[0] != "fleetmap" or parts[1] != self.run or parts[2] != "robot":
            raise ValueError(f"not a robot key of run {self.run}: {key!r}")
        return parts[3], parts[4]

    def node_of_alive(self, key: str) -> str:
        prefix = f"{self.root}/alive/"
        if not key.startswith(prefix):
            raise ValueError(f"not a liveliness key of run {self.run}: {key!r}")
        return key[len(prefix) :]
