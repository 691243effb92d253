"""The runtime every node shares (sim, agent, merger, monitor): its session, what it subscribes
to and serves with the handler of each, and the one place a message is decoded and handled, so
a message that fails to decode, or that breaks its handler, is counted as bad and dropped and
the node goes on (docs/architecture.md: Nodes).

A node registers its handlers, calls ready() (its subscriptions are declared and known to the
publishers it needs, then its liveliness token says it is ready), and then takes events with
step() or wait_until() from its own loop, which keeps the tick protocol: when a tick is ready
is each node's own rule.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from fleetmap.transport.accounting import BadMessages
from fleetmap.transport.bus import Bus, Event
from fleetmap.transport.codec import DecodeError


@dataclass(frozen=True)
class _Route:
    """Messages on keys matching pattern: decoded with decode, then given to handle(msg, key)."""

    pattern: tuple[str, ...]
    decode: Callable[[bytes], object]
    handle: Callable[[object, str], None]


def _matches(pattern: tuple[str, ...], key: str) -> bool:
    """Whether key matches a key expression's chunks, "*" standing for any one chunk."""
    chunks = key.split("/")
    if len(chunks) != len(pattern):
        return False
    return all(p in ("*", c) for p, c in zip(pattern, chunks, strict=True))


class NodeRuntime:
    """A node's session and its handlers.

    Parameters
    ----------
    bus : the node's session (transport.bus.Bus).
    bad : where bad messages are counted.
    """

    def __init__(self, bus: Bus, bad: BadMessages):
        self.bus = bus
        self.bad = bad
        self._routes: list[_Route] = []
        self._queries: list[tuple[tuple[str, ...], Callable[[Event], None]]] = []
        self._joined: Callable[[str], None] | None = None
        self._left: Callable[[str], None] | None = None

    def on_message(
        self,
        key_expr: str,
        decode: Callable[[bytes], object],
        handle: Callable[[object, str], None],
    ) -> None:
        """Subscribe to key_expr; each message is decoded and handled as handle(msg, key). A
        handler refuses a message by raising DecodeError (say, one of another robot)."""
        self.bus.subscribe(key_expr)
        self._routes.append(_Route(tuple(key_expr.split("/")), decode, handle))

    def on_query(self, key_expr: str, handle: Callable[[Event], None]) -> None:
        """Serve queries on key_expr with handle(event), in the node's loop (where its state is
        consistent); the handler replies with Bus.reply."""
        self.bus.serve(key_expr)
        self._queries.append((tuple(key_expr.split("/")), handle))

    def on_nodes(self, joined: Callable[[str], None], left: Callable[[str], None]) -> None:
        """Call joined(node_id) and left(node_id) as the run's nodes' tokens come and go."""
        self._joined, self._left = joined, left
        self.bus.watch_nodes()

    def ready(self, wait_for: list[str] = ()) -> None:
        """Wait until every key of wait_for has a subscriber this session knows of, then
        declare this node's liveliness token: it is ready."""
        if wait_for:
            self.bus.wait_for_subscribers(list(wait_for))
        self.bus.announce_alive()

    def step(self, poll_s: float = 0.5) -> bool:
        """Take one event (waiting up to poll_s) and handle it; False if none came."""
        ev = self.bus.next_event(poll_s)
        if ev is None:
            return False
        self.dispatch(ev)
        return True

    def wait_until(self, done: Callable[[], bool], limit_s: float | None = None) -> bool:
        """Take events until done() holds (True), or limit_s of wall time passed (False)."""
        deadline = None if limit_s is None else time.monotonic() + limit_s
        while not done():
            if deadline is not None and time.monotonic() > deadline:
                return False
            self.step()
        return True

    def dispatch(self, ev: Event) -> None:
        """Hand one event to its handler; a message that does not decode, or that breaks its
        handler, is counted as bad and dropped."""
        if ev.kind in ("joined", "left"):
            handle = self._joined if ev.kind == "joined" else self._left
            if handle is not None:
                handle(ev.key)
            return
        if ev.kind == "query":
            handler = next((h for p, h in self._queries if _matches(p, ev.key)), None)
            if handler is None:
                ev.query.drop()
                return
            self._guarded(ev.key, lambda: handler(ev), ev)
            return
        route = next((r for r in self._routes if _matches(r.pattern, ev.key)), None)
        if route is None:
            self.bad.drop(ev.key, "unexpected_key", "no handler")
            return
        self._guarded(ev.key, lambda: route.handle(route.decode(ev.payload), ev.key), None)

    def _guarded(self, key: str, work: Callable[[], None], query_ev: Event | None) -> None:
        try:
            work()
        except DecodeError as e:
            self.bad.drop(key, e.reason, str(e))
            _finish(query_ev)
        except Exception as e:  # one message must not end the node
            self.bad.failed(key, e)
            _finish(query_ev)

    def close(self) -> None:
        self.bus.close()


def _finish(query_ev: Event | None) -> None:
    """End a query its handler refused (the asker then gets no reply; one already finished
    stays so)."""
    if query_ev is None:
        return
    try:
        query_ev.query.drop()
    except Exception:  # noqa: BLE001 - finished already
        pass
