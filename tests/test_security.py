"""Who may join a run and what each node may say: user/password authentication, mutual TLS and
the router's access rules, with real Zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from fleetmap.transport.bus import free_tcp_port
from fleetmap.transport.certs import make_certificates
from fleetmap.transport.keys import Keys
from fleetmap.transport.messages import Clock
from fleetmap.transport.network import (
    MONITOR,
    SIM,
    NetworkSettings,
    access_rules,
    client_config,
    read_credentials,
    router_config,
    write_credentials,
)
from fleetmap.transport.settings import MERGER, OPERATOR

pytestmark = pytest.mark.network

ROBOTS = ("r0", "r1")
NODES = [SIM, MERGER, MONITOR, OPERATOR, *ROBOTS]
WAIT_S = 1.0  # how long a sample that should not arrive is waited for


def _router(network: NetworkSettings, keys: Keys, proto: str = "tcp"):
    hub = f"{proto}/127.0.0.1:{free_tcp_port()}"
    return zenoh.open(router_config(network, [hub], keys, ROBOTS, name=SIM)), hub


def _received(session: zenoh.Session, key_expr: str) -> list[str]:
    got: list[str] = []
    session.declare_subscriber(key_expr, lambda s: got.append(str(s.key_expr)))
    return got


def _wait_for(got: list, n: int, limit_s: float = 5.0) -> None:
    deadline = time.monotonic() + limit_s
    while len(got) < n and time.monotonic() < deadline:
        time.sleep(0.02)


@pytest.fixture()
def secret(tmp_path: Path) -> NetworkSettings:
    path = write_credentials(tmp_path / "credentials", NODES)
    return NetworkSettings(credentials=str(path))


def test_credentials_file_is_private_and_complete(secret):
    path = Path(secret.credentials)
    assert path.stat().st_mode & 0o777 == 0o600
    users = read_credentials(path)
    assert sorted(users) == sorted(NODES)
    assert len(set(users.values())) == len(NODES)  # one password each


def test_unauthenticated_and_wrong_password_clients_are_refused(secret, tmp_path):
    keys = Keys("sec")
    router, hub = _router(secret, keys)
    with router:
        for user, password in ((None, None), ("r0", "not-the-password")):
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps([hub]))
            conf.insert_json5("scouting/multicast/enabled", "false")
            if user:
                conf.insert_json5(
                    "transport/auth/usrpwd", json.dumps({"user": user, "password": password})
                )
            with pytest.raises(zenoh.ZError):
                zenoh.open(conf)
        with zenoh.open(client_config(secret, "r0", hub)):  # the right one gets in
            pass


def test_a_robot_cannot_speak_for_another_or_for_the_sim(secret):
    keys = Keys("sec")
    router, hub = _router(secret, keys)
    with (
        router,
        zenoh.open(client_config(secret, MERGER, hub)) as merger,
        zenoh.open(client_config(secret, "r0", hub)) as r0,
        zenoh.open(client_config(secret, "r1", hub)) as r1,
    ):
        deltas = _received(merger, keys.robots_all("delta"))
        clocks = _received(r0, keys.clock)
        time.sleep(0.3)  # the subscriptions reach the router
        r1.put(keys.robot("r0", "delta"), b"forged")  # r1 on r0's key
        r1.put(keys.clock, Clock(7, 7.0, {}, True).encode())  # a forged end of the run
        r1.put(keys.robot("r1", "delta"), b"own")
        _wait_for(deltas, 1)
        time.sleep(WAIT_S)
        assert deltas == [keys.robot("r1", "delta")]
        assert clocks == []
        # nor may a robot listen to another's goals
        goals = _received(r1, keys.robot("r0", "goal"))
        time.sleep(0.3)
        with zenoh.open(client_config(secret, SIM, hub)) as sim:
            sim.put(keys.clock, Clock(8, 8.0, {}, False).encode())
            _wait_for(clocks, 1)
            merger.put(keys.robot("r0", "goal"), b"goal")
            time.sleep(WAIT_S)
        assert clocks == [keys.clock]  # the sim's clock does arrive
        assert goals == []


def test_tls_needs_a_certificate_of_the_runs_authority(tmp_path):
    keys = Keys("tls")
    run_dir = make_certificates(tmp_path / "run", NODES)
    other = make_certificates(tmp_path / "other", NODES, authority="someone-else")
    network = NetworkSettings(credentials="", tls_dir=str(run_dir))
    router, hub = _router(network, keys, proto="tls")
    with router:
        with (
            zenoh.open(client_config(network, "r0", hub)) as r0,
            zenoh.open(client_config(network, MERGER, hub)) as merger,
        ):
            deltas = _received(merger, keys.robots_all("delta"))
            time.sleep(0.3)
            r0.put(keys.robot("r0", "delta"), b"own")
            r0.put(keys.robot("r1", "delta"), b"forged")
            _wait_for(deltas, 1)
            time.sleep(WAIT_S)
            assert deltas == [keys.robot("r0", "delta")]
        # a certificate of another authority, named as a node of the run, is refused
        stranger = NetworkSettings(credentials="", tls_dir=str(other))
        conf = client_config(stranger, "r0", hub)
        conf.insert_json5("connect/timeout_ms", '{"client": 2000}')
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf)


def test_access_rules_name_every_node_and_deny_by_default():
    rules = access_rules(Keys("x"), ROBOTS, by_user=True, by_cert=True)
    assert rules["default_permission"] == "deny"
    assert [s["usernames"] for s in rules["subjects"]] == [[n] for n in NODES]
    assert [s["cert_common_names"] for s in rules["subjects"]] == [[n] for n in NODES]
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["operator-put"]["key_exprs"] == ["fleetmap/x/control"]  # pause and resume only
    assert by_id["r0-put"]["key_exprs"] == [
        f"fleetmap/x/robot/r0/{c}" for c in ("delta", "fscan", "pose", "status", "tick", "cmd")
    ]
    assert "fleetmap/x/clock" in by_id["sim-put"]["key_exprs"]
    assert not any(
        "clock" in k for r in rules["rules"] if r["id"].startswith("r0-put") for k in r["key_exprs"]
    )


def test_settings_refuse_what_cannot_be_enforced():
    with pytest.raises(ValueError, match="access_control needs"):
        NetworkSettings(credentials="", access_control=True)
    with pytest.raises(ValueError, match="per-run secret"):
        NetworkSettings(router="tcp/10.0.0.1:7447")
    with pytest.raises(ValueError, match="endpoint"):
        NetworkSettings(router="10.0.0.1:7447", credentials="", access_control=False)
    with pytest.raises(ValueError, match="tls/"):
        NetworkSettings(
            router="tcp/10.0.0.1:7447", credentials="", tls_dir="certs", access_control=False
        )


@pytest.mark.slow
@pytest.mark.sim
def test_a_local_run_is_closed_to_strangers_and_forged_clocks(tmp_path, fleetmap_cli):
    """fleetmap run's own secret: a process on the host without it cannot join, and one with
    a robot's password (a compromised robot) can neither end the run with a forged clock nor
    put on another robot's keys."""
    import tomllib

    out = tmp_path / "run"
    # In real time: run as fast as it can, 30 s of sim time can be over before the forger
    # (after a stranger's 3 s of trying) connects, and it would forge nothing.
    run = fleetmap_cli(
        "run", "--robots", "2", "--max-sim-time", "30", "--realtime", "--out", str(out), "--quiet"
    )
    fleetmap_cli.wait_ready(out)
    config = tomllib.loads((out / "config.toml").read_text())
    hub, keys = config["run"]["hub"], Keys(config["run"]["run_id"])
    network = NetworkSettings(credentials=config["network"]["credentials"])
    assert Path(network.credentials).stat().st_mode & 0o777 == 0o600
    stranger = zenoh.Config()
    stranger.insert_json5("connect/endpoints", json.dumps([hub]))
    stranger.insert_json5("scouting/multicast/enabled", "false")
    stranger.insert_json5("connect/timeout_ms", '{"peer": 3000}')
    stranger.insert_json5("connect/exit_on_failure", '{"peer": true}')
    with pytest.raises(zenoh.ZError):
        zenoh.open(stranger)
    with zenoh.open(client_config(network, "r1", hub)) as r1:
        for k in range(5):
            r1.put(keys.clock, Clock(50 + k, 5.0 + k, {}, True).encode())
            r1.put(keys.robot("r0", "delta"), b"\x93\x01\x02\x03")
            time.sleep(0.5)
    text = fleetmap_cli.finish(run)
    assert run.returncode == 0, text[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["end_reason"] == "max_sim_time"
    assert metrics["sim_time_s"] == pytest.approx(30.0)
    assert not any(metrics["bad_messages"].values())  # nothing forged reached a node


def test_a_zenoh_configuration_file_is_read_first_and_fleetmaps_settings_win(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: true } },\n'
        "  transport: { link: { tx: { lease: 4321 } } } }\n"
    )
    network = NetworkSettings(credentials="", access_control=False, zenoh_config=str(path))
    conf = client_config(network, "r0", "tcp/127.0.0.1:7447")
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 4321  # the user's
    assert json.loads(conf.get_json("mode")) == "client"  # fleetmap's
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    (tmp_path / "bad.json5").write_text("{ mode: ")
    with pytest.raises(ValueError, match="network.zenoh_config: .*bad.json5"):
        client_config(
            NetworkSettings(
                credentials="", access_control=False, zenoh_config=str(tmp_path / "bad.json5")
            ),
            "r0",
            "",
        )
    with pytest.raises(ValueError, match="network.zenoh_config: no such file"):
        client_config(
            NetworkSettings(
                credentials="", access_control=False, zenoh_config=str(tmp_path / "missing.json5")
            ),
            "r0",
            "",
        )


@pytest.mark.sim
def test_a_sim_whose_nodes_never_come_names_them(tmp_path):
    from fleetmap.sim.config import SimConfig
    from fleetmap.sim.node import run_sim
    from fleetmap.sim.worlds import depot_starts, load_world
    from fleetmap.transport.settings import RunSettings

    config = SimConfig(world_size_m=(14.0, 10.0))
    world = load_world(config.world, 0, config.world_size_m, config.resolution_m)
    starts = depot_starts(world.truth, 2, 0, config.robot_radius_m)
    run = RunSettings(
        run_id="lonely",
        hub=f"tcp/127.0.0.1:{free_tcp_port()}",
        robots=("r0", "r1"),
        starts=tuple(tuple(s) for s in starts),
        out_dir=str(tmp_path),
    )
    network = NetworkSettings(credentials="", access_control=False, join_limit_s=1.0)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"merger, r0, r1 never joined within 1 s"):
        run_sim(run, config, network=network)
    assert time.monotonic() - t0 < 60.0
