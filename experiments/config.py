"""A run's whole configuration: [run], [sim], [agent], [merger], [link] and [network] tables,
loaded from TOML with unknown keys rejected, overridden by CLI flags, and written back
resolved."""

from __future__ import annotations

import dataclasses
import subprocess
import tomllib
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from fleetmap.agents.config import AgentConfig
from fleetmap.gridmap.cells import LOGODDS_MODEL, cell_model
from fleetmap.merger.config import MergerConfig
from fleetmap.sim.config import SimConfig
from fleetmap.transport.encodings import encoding
from fleetmap.transport.link import LinkConfig
from fleetmap.transport.network import NetworkSettings
from fleetmap.transport.settings import RunSettings, dump_toml, from_table, to_table

TABLES = ("run", "sim", "agent", "merger", "link", "network")


@dataclass(frozen=True)
class RunConfig:
    run: RunSettings = field(default_factory=RunSettings)
    sim: SimConfig = field(default_factory=SimConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    merger: MergerConfig = field(default_factory=MergerConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    network: NetworkSettings = field(default_factory=NetworkSettings)

    def replace(self, **tables: dict[str, Any]) -> RunConfig:
        """A copy with fields of tables replaced, e.g. replace(sim={"world": "maze"})."""
        new = {}
        for name, changes in tables.items():
            if name not in TABLES:
                raise ValueError(f"unknown config table [{name}]")
            current = to_table(getattr(self, name))
            current.update(changes)
            new[name] = from_table(type(getattr(self, name)), current, name)
        config = dataclasses.replace(self, **new)
        config.check()
        return config

    def check(self) -> None:
        """Rules across tables (each table checks its own fields)."""
        try:
            model = cell_model(self.run.cell_model)
        except ValueError as e:
            raise ValueError(f"run.cell_model: {e}") from e
        if model is not LOGODDS_MODEL and not self.run.known_starts:
            raise ValueError("run.cell_model: unknown starts (map alignment) need logodds")
        if model is not LOGODDS_MODEL and self.agent.scan_matching:
            raise ValueError("run.cell_model: agent.scan_matching needs logodds")
        self.agent.check_sent_as(encoding(self.run.encoding).cells)
        if self.merger.joint_graph and not self.agent.sends_submaps(
            encoding(self.run.encoding).cells
        ):
            raise ValueError(
                "merger.joint_graph places the robots' submaps: it needs agent.send_submaps "
                "with loop closure and a delta encoding (sparse, sparse-z or patch)"
            )
        self._check_link()

    def _check_link(self) -> None:
        link, cells = self.link, encoding(self.run.encoding).cells
        if cells == "scans" and link.constrained:
            raise ValueError(
                "run.encoding scan forwards every scan once and cannot repair "
                "losses or wait for a link: use an unlimited link"
            )
        if cells == "known_box" and link.cap_bytes_per_s > 0:
            raise ValueError(
                f"run.encoding {self.run.encoding} sends the whole map box every "
                "period and cannot be split to fit link.cap_bytes_per_s: use "
                "sparse-z, sparse or patch"
            )
        round_trip = 2 * link.latency_s + self.agent.publish_period_s
        if link.constrained and self.agent.ack_timeout_s <= round_trip:
            raise ValueError(
                f"agent.ack_timeout_s ({self.agent.ack_timeout_s}) must exceed "
                f"2 x link.latency_s + agent.publish_period_s ({round_trip})"
            )
        if 0 < link.cap_bytes_per_s < 4 * link.overhead_bytes + 200:
            raise ValueError(
                f"link.cap_bytes_per_s {link.cap_bytes_per_s} leaves no room for "
                f"a message of a few cells ({link.overhead_bytes} B overhead each)"
            )


def config_from_dict(data: dict[str, Any], where: str = "config") -> RunConfig:
    """Build a RunConfig from parsed TOML; [meta] is ignored (it records versions)."""
    for key in data:
        if key not in TABLES and key != "meta":
            raise ValueError(f"{where}: unknown table [{key}] (known: {', '.join(TABLES)})")
    try:
        return RunConfig().replace(**{t: data[t] for t in TABLES if t in data})
    except ValueError as e:  # the field is named; name the file too
        raise ValueError(f"{where}: {e}") from e


def config_from_toml(text: str, where: str) -> RunConfig:
    """A RunConfig from TOML text (where names its source in errors)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{where}: cannot read config: {e}") from e
    return config_from_dict(data, where)


def load_config(path: str | Path | None) -> RunConfig:
    """Read a run configuration TOML (None gives the defaults)."""
    if path is None:
        return RunConfig()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path}: cannot read config: {e}") from e
    return config_from_dict(data, str(path))


def config_sets(path: str | Path | None, table: str, key: str) -> bool:
    """Whether the run configuration TOML at path (None: no file) sets [table] key."""
    if path is None:
        return False
    data = tomllib.loads(Path(path).read_text())  # load_config has read it: no new errors
    return isinstance(data.get(table), dict) and key in data[table]


def write_config(config: RunConfig, path: Path) -> None:
    """Write the resolved configuration with versions and the git revision in [meta]."""
    tables = {t: to_table(getattr(config, t)) for t in TABLES}
    tables["meta"] = {
        "versions": [
            f"{p}={_version(p)}"
            for p in ("fleetmap", "numpy", "numba", "eclipse-zenoh", "pybullet")
        ],
        "git_revision": git_revision(),
    }
    path.write_text(dump_toml(tables))


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "unknown"


def git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            timeout=5,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
