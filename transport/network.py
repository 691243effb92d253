"""How a run's nodes reach each other and who may say what: the [network] table, the Zenoh
configurations of the nodes and of the run's router, and the router's access rules.

Every run is a star. One Zenoh router carries all traffic and every node is its client: the sim
is that router on one host (it listens on run.hub), or network.router names one that already
runs (`fleetmap router`, or a stock zenohd with the configuration `fleetmap router --write`
writes). Clients talk only through the router, so its rules are the whole policy:

- authentication: user/password (network.credentials, a Zenoh dictionary file of `user:password`
  lines; each node's user is its node id) and/or mutual TLS (network.tls_dir, as
  `fleetmap certs` makes it: ca.pem, and NODE.pem / NODE.key whose common name is the node id);
- access control: a robot may put only on its own keys and subscribe only to its own inbound
  channels and the clock; only the merger puts goals, acks and the map; only the sim the clock,
  scans and links; each node declares only its own liveliness token.
"""

from __future__ import annotations

import json
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from fleetmap.transport.keys import (
    MERGER_HEARS,
    ROBOT_ASKS,
    ROBOT_HEARS,
    ROBOT_SENDS,
    Keys,
    check_id,
)
from fleetmap.transport.settings import MERGER, MONITOR, OPERATOR, SIM, fleet_nodes

ROUTER = "router"  # the certificate name of a router that is not the sim

# A node may start before its hub listens (a run starts all its processes at once): it tries
# to connect again after 50 ms, then at most every 400 ms, where Zenoh's default waits 1 s,
# then up to 4 s, after a failed try; and it gives up after CONNECT_LIMIT_MS, where a Zenoh
# client gives up at its first failure.
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 400, "period_increase_factor": 2.0}
CONNECT_LIMIT_MS = 60_000


@dataclass(frozen=True)
class NetworkSettings:
    """The [network] table."""

    router: str = ""  # endpoint of a running router every node joins; "": the sim is the router
    # A dictionary file of user:password lines; "auto": fleetmap run makes one per run; "": none
    credentials: str = "auto"
    tls_dir: str = ""  # ca.pem and NODE.pem/NODE.key (fleetmap certs); "": no TLS
    access_control: bool = True  # the router's rules (needs credentials or TLS to know nodes)
    zenoh_config: str = ""  # a Zenoh JSON5 file read first; fleetmap's settings go on top
    # Wall time [s] the sim waits for every node to report ready before tick 0: robots on
    # other hosts are started by hand (on one host a run is ready in seconds).
    join_limit_s: float = 600.0

    def __post_init__(self) -> None:
        if not 0 < self.join_limit_s <= 86_400:
            raise ValueError(f"network.join_limit_s must be in (0, 86400], got {self.join_limit_s}")
        if self.access_control and not (self.credentials or self.tls_dir):
            raise ValueError(
                "network.access_control needs network.credentials or "
                "network.tls_dir: the router cannot tell nodes apart without them"
            )
        if self.router and self.credentials == "auto":
            raise ValueError(
                "network.router: an existing router cannot know a per-run secret; "
                "set network.credentials to the file the router was given "
                '(fleetmap credentials makes one), or "" for none'
            )
        if self.router:
            _check_endpoint(self.router, "network.router", self.tls_dir)


OPEN = NetworkSettings(credentials="", access_control=False)  # tests and tools on loopback


def _check_endpoint(endpoint: str, field: str, tls_dir: str) -> None:
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls", "udp", "quic") or not rest:
        raise ValueError(f"{field} must be an endpoint such as tcp/10.0.0.1:7447, got {endpoint!r}")
    if tls_dir and proto != "tls":
        raise ValueError(
            f"{field}: network.tls_dir is set, so the endpoint must be tls/..., got {endpoint!r}"
        )


def hub_endpoint(network: NetworkSettings, hub: str) -> str:
    """The endpoint every client connects to: the named router, or the sim's hub (tls/ when the
    run uses TLS)."""
    if network.router:
        return network.router
    if network.tls_dir:
        return "tls/" + hub.split("/", 1)[1]
    return hub


def _base_config(network: NetworkSettings, mode: str) -> zenoh.Config:
    if network.zenoh_config:
        path = Path(network.zenoh_config)
        if not path.is_file():
            raise ValueError(f"network.zenoh_config: no such file {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as e:
            first = str(e).splitlines()[0] if str(e) else "unreadable"
            raise ValueError(f"network.zenoh_config: {path}: {first}") from e
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def _tls(network: NetworkSettings, node_id: str, side: str) -> dict:
    folder = Path(network.tls_dir)
    cert, key = folder / f"{node_id}.pem", folder / f"{node_id}.key"
    for path in (folder / "ca.pem", cert, key):
        if not path.is_file():
            raise ValueError(
                f"network.tls_dir: no {path.name} in {folder} (fleetmap certs "
                "makes ca.pem and NODE.pem/NODE.key)"
            )
    return {
        "root_ca_certificate": str(folder / "ca.pem"),
        "enable_mtls": True,
        f"{side}_private_key": str(key),
        f"{side}_certificate": str(cert),
    }


def client_config(network: NetworkSettings, node_id: str, hub: str) -> zenoh.Config:
    """A node's session: a client of the run's router, authenticated as node_id."""
    conf = _base_config(network, "client")
    conf.insert_json5("connect/endpoints", json.dumps([hub_endpoint(network, hub)]))
    conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    conf.insert_json5("connect/timeout_ms", json.dumps({"client": CONNECT_LIMIT_MS}))
    conf.insert_json5("listen/endpoints", "[]")
    if network.credentials:
        password = node_password(Path(network.credentials), node_id)
        _insert(conf, "transport/auth/usrpwd", {"user": node_id, "password": password})
    if network.tls_dir:
        _insert(conf, "transport/link/tls", _tls(network, node_id, "connect"))
    return conf


def _insert(conf: zenoh.Config, prefix: str, fields: dict) -> None:
    """Set fields under prefix one by one, keeping what a zenoh_config file set beside them."""
    for key, value in fields.items():
        conf.insert_json5(f"{prefix}/{key}", json.dumps(value))


def router_config(
    network: NetworkSettings,
    listen: list[str],
    keys: Keys | None,
    robots: tuple[str, ...],
    name: str = ROUTER,
) -> zenoh.Config:
    """The run's router: listens on listen, admits only known nodes and enforces
    access_rules(keys, robots) (keys None: no rules, a router shared by any run)."""
    conf = _base_config(network, "router")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", "[]")
    if network.credentials:
        path = Path(network.credentials)
        read_credentials(path)  # a malformed file fails here, with its line named
        _insert(conf, "transport/auth/usrpwd", {"dictionary_file": str(path)})
    if network.tls_dir:
        _insert(conf, "transport/link/tls", _tls(network, name, "listen"))
    if network.access_control and keys is not None:
        conf.insert_json5(
            "access_control",
            json.dumps(
                access_rules(keys, robots, bool(network.credentials), bool(network.tls_dir))
            ),
        )
    return conf


MAX_CONFIG_BYTES = 1 << 20  # a run's configuration fetched from the wire


def fetch_config(run_id: str, node_id: str, network: NetworkSettings, limit_s: float = 60.0) -> str:
    """The run's configuration (TOML text) as its sim serves it through network.router,
    asked for as node_id until the sim answers or limit_s passes."""
    if not network.router:
        raise ValueError("fetching a run's configuration needs network.router")
    keys = Keys(run_id)
    deadline = time.monotonic() + limit_s
    with zenoh.open(client_config(network, node_id, network.router)) as session:
        while True:
            for reply in session.get(keys.config, timeout=2.0):
                if reply.ok is None:
                    continue
                payload = reply.ok.payload.to_bytes()
                if len(payload) > MAX_CONFIG_BYTES:
                    raise ValueError(
                        f"{keys.config}: a configuration of {len(payload)} "
                        f"bytes (at most {MAX_CONFIG_BYTES})"
                    )
                try:
                    return payload.decode()
                except UnicodeDecodeError as e:
                    raise ValueError(f"{keys.config}: the configuration is not UTF-8") from e
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"no sim of run {run_id} answered on {network.router} within {limit_s:.0f} s"
                )
            time.sleep(0.5)


# Access control ---------------------------------------------------------------------------


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": key_exprs,
    }


def _role_rules(
    role: str, sends: list[str], hears: list[str], serves: list[str], asks: list[str]
) -> list[dict]:
    """A role's rules: what it may put, subscribe to (and be sent), answer queries on, and
    ask."""
    rules = []
    if sends:
        rules.append(_rule(f"{role}-put", ["put"], "ingress", sends))
    if hears:
        rules += [
            _rule(f"{role}-sub", ["declare_subscriber"], "ingress", hears),
            _rule(f"{role}-sub-data", ["put"], "egress", hears),
        ]
    if serves:
        rules += [
            _rule(f"{role}-serve", ["declare_queryable", "reply"], "ingress", serves),
            _rule(f"{role}-serve-queries", ["query"], "egress", serves),
        ]
    if asks:
        rules += [
            _rule(f"{role}-ask", ["query"], "ingress", asks),
            _rule(f"{role}-ask-replies", ["reply", "declare_queryable"], "egress", asks),
        ]
    return rules


def _node_rules(keys: Keys, node_id: str) -> list[dict]:
    """Every node: its own liveliness token, seeing the others', and reading the run's
    configuration."""
    return [
        _rule(f"{node_id}-token", ["liveliness_token"], "ingress", [keys.alive(node_id)]),
        _rule(
            f"{node_id}-watch",
            ["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            [keys.alive_all],
        ),
        _rule(f"{node_id}-watch-tokens", ["liveliness_token", "reply"], "egress", [keys.alive_all]),
        # Who listens where is no secret inside a run; a publisher waits until it knows its
        # subscribers (Bus.wait_for_subscribers), which may subscribe with wildcards.
        _rule(
            f"{node_id}-interest",
            ["declare_subscriber", "declare_queryable"],
            "egress",
            [f"{keys.root}/**"],
        ),
    ]


def role_keys(keys: Keys, node_id: str) -> tuple[list[str], list[str], list[str], list[str]]:
    """(sends, hears, serves, asks) key expressions of node_id."""
    everyone = keys.robots_all
    if node_id == SIM:
        return (
            [everyone("scan"), everyone("link"), keys.clock],
            [everyone("cmd"), keys.done, keys.verdict],
            [keys.config, everyone("enter")],
            [],
        )
    if node_id == MERGER:
        return (
            [everyone("goal"), everyone("ack"), keys.map, keys.done],
            [everyone(c) for c in MERGER_HEARS] + [keys.clock, keys.control],
            [everyone("resume")],
            [everyone("snapshot"), keys.config],
        )
    if node_id == MONITOR:
        return [keys.verdict], [keys.map, keys.clock], [], [keys.config]
    if node_id == OPERATOR:
        return [keys.control], [], [], [keys.config]
    own = [keys.robot(node_id, c) for c in ROBOT_SENDS]
    return (
        own,
        [keys.robot(node_id, c) for c in ROBOT_HEARS] + [keys.clock],
        [keys.robot(node_id, "snapshot")],
        [keys.config, *(keys.robot(node_id, c) for c in ROBOT_ASKS)],
    )


def access_rules(keys: Keys, robots: tuple[str, ...], by_user: bool, by_cert: bool) -> dict:
    """Zenoh access control for one run: deny by default, each node allowed what its role
    needs. A node is known by its user name and/or its certificate's common name (both must
    match when both are used)."""
    if not (by_user or by_cert):
        raise ValueError("access rules need user names or certificate names to know nodes by")
    rules, subjects, policies = [], [], []
    for node_id in fleet_nodes([check_id(r, "robot id") for r in robots]):
        own = _node_rules(keys, node_id) + _role_rules(node_id, *role_keys(keys, node_id))
        rules += own
        subject = {"id": f"subject-{node_id}"}
        if by_user:
            subject["usernames"] = [node_id]
        if by_cert:
            subject["cert_common_names"] = [node_id]
        subjects.append(subject)
        policies.append(
            {
                "id": f"policy-{node_id}",
                "rules": [r["id"] for r in own],
                "subjects": [subject["id"]],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# Credentials -------------------------------------------------------------------------------


def write_credentials(path: Path, node_ids: list[str]) -> Path:
    """A new dictionary file of node_id:password lines (random passwords), readable by its
    owner only (mode 0600, set as it is created)."""
    for node_id in node_ids:
        check_id(node_id, "node id")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_private(path, "".join(f"{n}:{secrets.token_urlsafe(24)}\n" for n in node_ids).encode())
    return path


def write_private(path: Path, data: bytes) -> None:
    """Write data to path, readable by its owner only (mode 0600 from the moment it exists)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # an existing file keeps its mode through O_CREAT


def read_credentials(path: Path) -> dict[str, str]:
    """{user: password} of a dictionary file; ValueError naming the file and line if bad."""
    if str(path) == "auto":
        raise ValueError(
            'network.credentials is "auto", which only fleetmap run resolves '
            "(it makes the run's secret): a node or router started on its own "
            "needs the file's path"
        )
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"network.credentials: cannot read {path}: {e.strerror}") from e
    users: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not password:
            raise ValueError(f"{path}:{number}: network.credentials lines are user:password")
        users[user] = password
    return users


def node_password(path: Path, node_id: str) -> str:
    users = read_credentials(path)
    if node_id not in users:
        raise ValueError(f"network.credentials: {path} has no line for {node_id!r}")
    return users[node_id]
