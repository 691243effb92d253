"""A fleet on several hosts, made on one machine: the router, the run's host (sim, merger and
monitor) and each robot in a Linux network namespace of its own, joined to the router's by a
veth pair, with addresses only on those veths. The robots join by hand, as on another host:
the router's endpoint, the run id and their own id; the configuration comes from the wire.
The run's metrics must equal the same run's on one host (wall-clock fields aside)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest

from fleetmap.experiments.orchestrator import PYTHON_ARGV, fleetmap_env
from fleetmap.transport.certs import make_certificates
from fleetmap.transport.network import MONITOR, ROUTER, SIM, write_credentials
from fleetmap.transport.settings import MERGER

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.sim]

ROBOTS = ("r0", "r1")
PORT = 7447
RUN_S = "20"  # sim time of the run [s]
LIMIT_S = 300  # wall time any process of the test may take
WALL_CLOCK = ("compute_s", "realtime_factor", "wall_time_s")


def _sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True, timeout=30)


def _can_make_namespaces() -> str:
    if shutil.which("ip") is None:
        return "no ip command"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"fm-probe-{uuid.uuid4().hex[:6]}"
    try:
        _sh("ip", "netns", "add", probe)
    except (subprocess.CalledProcessError, OSError) as e:
        return f"ip netns add failed: {e}"
    _sh("ip", "netns", "del", probe)
    return ""


class Hosts:
    """Namespaces "router" and one per other host, each joined to the router's by a veth pair
    on 10.<net>.<k>.0/30 (router side .1, host side .2)."""

    def __init__(self, names: list[str]):
        tag = uuid.uuid4().hex[:6]
        self.net = 100 + int(tag, 16) % 100
        self.ns = {n: f"fm-{tag}-{n}" for n in ["router", *names]}
        self.router_ip: dict[str, str] = {}
        for ns in self.ns.values():
            _sh("ip", "netns", "add", ns)
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
        for k, name in enumerate(names, start=1):
            a, b = f"fm{tag}{k}a", f"fm{tag}{k}b"
            _sh(
                "ip",
                "link",
                "add",
                a,
                "netns",
                self.ns["router"],
                "type",
                "veth",
                "peer",
                "name",
                b,
                "netns",
                self.ns[name],
            )
            _sh("ip", "-n", self.ns["router"], "addr", "add", f"10.{self.net}.{k}.1/30", "dev", a)
            _sh("ip", "-n", self.ns[name], "addr", "add", f"10.{self.net}.{k}.2/30", "dev", b)
            _sh("ip", "-n", self.ns["router"], "link", "set", a, "up")
            _sh("ip", "-n", self.ns[name], "link", "set", b, "up")
            self.router_ip[name] = f"10.{self.net}.{k}.1"

    def start(self, host: str, args: list[str], log: Path) -> subprocess.Popen:
        with open(log, "w") as out:
            return subprocess.Popen(
                ["ip", "netns", "exec", self.ns[host], *PYTHON_ARGV, "-m", "fleetmap", *args],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=fleetmap_env(),
            )

    def close(self) -> None:
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def one_host(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("one-host")
    _run_cli(
        ["run", "--robots", str(len(ROBOTS)), "--max-sim-time", RUN_S, "--out", str(out), "--quiet"]
    )
    return json.loads((out / "metrics.json").read_text())


def _run_cli(args: list[str]) -> None:
    subprocess.run(
        [*PYTHON_ARGV, "-m", "fleetmap", *args],
        check=True,
        env=fleetmap_env(),
        timeout=LIMIT_S,
        capture_output=True,
    )


def _without_wall_clock(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in WALL_CLOCK}


def _several_hosts(tmp: Path, secure: bool) -> dict:
    reason = _can_make_namespaces()
    if reason:
        pytest.skip(reason)
    hosts = Hosts(["run", *ROBOTS])
    proto = "tls" if secure else "tcp"
    secrets = []
    if secure:
        creds = write_credentials(tmp / "credentials", [SIM, MERGER, MONITOR, *ROBOTS])
        certs = make_certificates(
            tmp / "certs",
            [ROUTER, SIM, MERGER, MONITOR, *ROBOTS],
            hosts=tuple(hosts.router_ip.values()),
        )
        secrets = ["--credentials", str(creds), "--tls-dir", str(certs)]
        network = f'credentials = "{creds}"\ntls_dir = "{certs}"\n'
    else:
        network = 'credentials = ""\naccess_control = false\n'
    router_toml = tmp / "fleet.toml"  # the router's and the run's
    router_toml.write_text(
        f'[run]\nrun_id = "multi"\nrobots = {list(ROBOTS)!r}\n[network]\n{network}'.replace(
            "'", '"'
        )
    )
    out = tmp / "run"
    procs = []
    try:
        procs.append(
            hosts.start(
                "router",
                ["router", "--listen", f"{proto}/0.0.0.0:{PORT}", "--config", str(router_toml)],
                tmp / "router.log",
            )
        )
        for r in ROBOTS:
            procs.append(
                hosts.start(
                    r,
                    [
                        "agent",
                        "--router",
                        f"{proto}/{hosts.router_ip[r]}:{PORT}",
                        "--run-id",
                        "multi",
                        "--id",
                        r,
                        "--out",
                        str(out),
                        *secrets,
                    ],
                    tmp / f"{r}.log",
                )
            )
        run = hosts.start(
            "run",
            [
                "run",
                "--robots",
                str(len(ROBOTS)),
                "--max-sim-time",
                RUN_S,
                "--out",
                str(out),
                "--router",
                f"{proto}/{hosts.router_ip['run']}:{PORT}",
                "--run-id",
                "multi",
                "--only",
                "sim,merger",
                "--quiet",
                "--config",
                str(router_toml),
            ],
            tmp / "run.log",
        )
        procs.append(run)
        code = run.wait(timeout=LIMIT_S)
        assert code == 0, (tmp / "run.log").read_text()[-2000:]
        for p in procs[1:-1]:
            assert p.wait(timeout=60) == 0
        return json.loads((out / "metrics.json").read_text())
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
        hosts.close()


def test_a_fleet_on_several_hosts_measures_what_one_host_does(one_host, tmp_path):
    metrics = _several_hosts(tmp_path, secure=False)
    assert _without_wall_clock(metrics) == _without_wall_clock(one_host)
    assert metrics["map_quality"]["coverage"] > 0.1


def test_several_hosts_over_mutual_tls_with_passwords_and_access_rules(one_host, tmp_path):
    metrics = _several_hosts(tmp_path, secure=True)
    assert _without_wall_clock(metrics) == _without_wall_clock(one_host)
    assert metrics["bad_messages"] == one_host["bad_messages"]
