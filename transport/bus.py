"""A node's Zenoh session (a client of the run's router, or the sim's router itself: see
transport.network) and a small bus that turns subscriptions, queries and liveliness changes
into one ordered event queue."""

from __future__ import annotations

import logging
import queue
import random
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from fleetmap.transport.accounting import ByteCounter
from fleetmap.transport.keys import Keys
from fleetmap.transport.network import (
    OPEN,
    NetworkSettings,
    client_config,
    hub_endpoint,
    router_config,
)

log = logging.getLogger(__name__)


HUB_PORTS_FROM = 10000  # hub ports are drawn from here up to the kernel's ephemeral range


def ephemeral_ports_from() -> int:
    """The lowest port the kernel hands out for port 0 (Linux's ip_local_port_range; 32768,
    Linux's default, where that cannot be read)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for a run's hub), below the ephemeral
    range. A run starts all its nodes at once and each listens on port 0 as well: an ephemeral
    port could be the very one chosen for the hub, taken before the sim binds it."""
    top = ephemeral_ports_from()
    if top <= HUB_PORTS_FROM:
        raise RuntimeError(
            f"the ephemeral port range starts at {top}: no room below it for "
            f"hub ports (from {HUB_PORTS_FROM})"
        )
    for _ in range(200):
        port = random.randrange(HUB_PORTS_FROM, top)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue  # in use
            return port
    raise RuntimeError(
        f"no free TCP port on 127.0.0.1 in {HUB_PORTS_FROM}..{top - 1} after 200 tries"
    )


@dataclass(frozen=True)
class Event:
    """One thing that happened: a message (kind "msg"), a node joining/leaving, or a query
    to answer (kind "query": reply with Bus.reply, from the node's own loop)."""

    kind: str  # "msg", "joined", "left", "query"
    key: str
    payload: bytes = b""  # a message's, or a query's (b"": none)
    query: zenoh.Query | None = None


class Bus:
    """A node's Zenoh session: reliable blocking publishers, one inbox for all events.

    Parameters
    ----------
    keys : the run's key expressions.
    node_id : this node's id (liveliness token name, user name, certificate name).
    hub : the sim's hub endpoint, e.g. "tcp/127.0.0.1:7447" (unused with network.router).
    is_hub : be the run's router, listening on the hub endpoint (the sim on one host).
    network : authentication, TLS and access control (transport.network).
    robots : the run's robots, for the router's access rules.
    """

    def __init__(
        self,
        keys: Keys,
        node_id: str,
        hub: str,
        is_hub: bool = False,
        network: NetworkSettings = OPEN,
        robots: tuple[str, ...] = (),
    ):
        self.keys = keys
        self.node_id = node_id
        conf = (
            router_config(network, [hub_endpoint(network, hub)], keys, robots, name=node_id)
            if is_hub
            else client_config(network, node_id, hub)
        )
        self.session = zenoh.open(conf)
        self.inbox: queue.SimpleQueue[Event] = queue.SimpleQueue()
        self.counter = ByteCounter()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list = []
        self._token = None

    def subscribe(self, key_expr: str) -> None:
        """Deliver every sample on key_expr to the inbox."""

        def on_sample(sample: zenoh.Sample) -> None:
            self.inbox.put(Event("msg", str(sample.key_expr), sample.payload.to_bytes()))

        self._handles.append(self.session.declare_subscriber(key_expr, on_sample))

    def watch_nodes(self) -> None:
        """Deliver liveliness joins and leaves of the run's nodes to the inbox."""

        def on_token(sample: zenoh.Sample) -> None:
            kind = "joined" if sample.kind == zenoh.SampleKind.PUT else "left"
            self.inbox.put(Event(kind, self.keys.node_of_alive(str(sample.key_expr))))

        self._handles.append(
            self.session.liveliness().declare_subscriber(
                self.keys.alive_all, on_token, history=True
            )
        )

    def serve(self, key: str) -> None:
        """Deliver queries on key to the inbox (answered in the node's loop, where its state
        is consistent, not in Zenoh's thread)."""

        def on_query(query: zenoh.Query) -> None:
            asked = query.payload.to_bytes() if query.payload is not None else b""
            self.inbox.put(Event("query", str(query.key_expr), asked, query))

        self._handles.append(self.session.declare_queryable(key, on_query))

    def serve_constant(self, key: str, payload: bytes) -> None:
        """Answer every query on key with payload, from Zenoh's thread (it never changes)."""

        def on_query(query: zenoh.Query) -> None:
            query.reply(key, payload)

        self._handles.append(self.session.declare_queryable(key, on_query))

    def reply(self, query: zenoh.Query, payloads: list[bytes], robot: str, channel: str) -> None:
        """Answer a query with payloads (counted as robot's channel), then finish it."""
        key = str(query.key_expr)
        for payload in payloads:
            query.reply(key, payload)
            self.counter.add(robot, channel, len(payload))
        query.drop()

    def query(self, key: str, timeout_s: float, payload: bytes | None = None) -> list[bytes]:
        """Every reply to a query on key (with payload) within timeout_s (none if nobody
        serves it)."""
        replies = self.session.get(
            key,
            timeout=timeout_s,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            payload=payload,
        )
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    def alive_nodes(self, timeout_s: float = 2.0) -> set[str]:
        """The nodes of the run whose liveliness tokens are declared now."""
        replies = self.session.liveliness().get(self.keys.alive_all, timeout=timeout_s)
        return {self.keys.node_of_alive(str(r.ok.key_expr)) for r in replies if r.ok is not None}

    def announce_alive(self) -> None:
        """Declare this node's liveliness token (after its subscriptions: it means ready)."""
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.node_id))

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[key] = pub
        return pub

    def wait_for_subscribers(self, keys: list[str], timeout_s: float = 600.0) -> None:
        """Block until every key has a subscriber this session knows of. A node calls it before
        it reports ready: a message put on a key whose subscriber's declaration has not reached
        this session yet is lost, and a run at tick 0 would wait for it for ever (a node's
        token can reach the sim before another node's subscriptions reach it)."""
        deadline = time.monotonic() + timeout_s
        waiting = list(keys)
        while waiting:
            waiting = [k for k in waiting if not self._publisher(k).matching_status.matching]
            if waiting and time.monotonic() > deadline:
                raise RuntimeError(
                    f"{self.node_id}: no subscriber after {timeout_s:.0f} s on {', '.join(waiting)}"
                )
            if waiting:
                time.sleep(0.005)

    def publish(
        self, key: str, payload: bytes, robot: str | None = None, channel: str | None = None
    ) -> None:
        """Put payload on key; when robot and channel are given the bytes are counted."""
        self._publisher(key).put(payload)
        if robot is not None and channel is not None:
            self.counter.add(robot, channel, len(payload))

    def next_event(self, poll_s: float = 0.5) -> Event | None:
        """The next event, or None after poll_s (callers loop; nothing acts on the timeout)."""
        try:
            return self.inbox.get(timeout=poll_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for h in self._handles:
            h.undeclare()
        for p in self._publishers.values():
            p.undeclare()
        self._handles.clear()
        self._publishers.clear()
        self.session.close()


def run_router(conf: zenoh.Config, listen: list[str]) -> None:
    """Run a Zenoh router until interrupted (nodes on other machines connect to it)."""
    with zenoh.open(conf):
        log.info("router listening on %s", ", ".join(listen))
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


def _listening(endpoint: str, timeout_s: float = 2.0) -> bool:
    """Whether a TCP (or TLS) endpoint accepts connections now; other kinds count as yes."""
    kind, _, address = endpoint.partition("/")
    if kind not in ("tcp", "tls"):
        return True
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def send_control(
    run_id: str, hub: str, network: NetworkSettings, paused: bool, limit_s: float = 30.0
) -> None:
    """Pause (paused) or resume exploration of a running fleet, as its operator: once the
    run's merger listens (within limit_s of wall time, else RuntimeError), one Control."""
    from fleetmap.transport.messages import Control
    from fleetmap.transport.settings import OPERATOR

    keys = Keys(run_id)
    endpoint = network.router or hub
    if not _listening(endpoint):
        raise RuntimeError(f"nothing listens at {endpoint}: is run {run_id} still going?")
    bus = Bus(keys, OPERATOR, hub, network=network)
    try:
        try:
            bus.wait_for_subscribers([keys.control], timeout_s=limit_s)
        except RuntimeError as e:
            raise RuntimeError(
                f"no merger of run {run_id} listens at {network.router or hub} "
                f"(within {limit_s:.0f} s): is the run still going?"
            ) from e
        bus.publish(keys.control, Control(paused).encode())
    finally:
        bus.close()
