"""The link model: one robot <-> merger link in sim time (docs/concepts.md: Fleet bandwidth).

Each sender owns one `LinkSender` per link direction. It holds a byte budget (a token bucket
at most one second deep), seeded message loss, a fixed latency and the reachability the sim
reports on the robot's `link` key. Senders ask `room()` before building a message and size it
to fit; what does not fit stays with the sender (an agent's dirty cells, the merger's newest
goal and its unsent acks), so nothing queues without bound and nothing bypasses the cap.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fleetmap.transport.accounting import ZENOH_TCP_OVERHEAD_BYTES
from fleetmap.transport.messages import Ack, Goal

UP, DOWN = 0, 1  # directions: agent -> merger, merger -> agent (seed streams)


@dataclass(frozen=True)
class LinkConfig:
    """Per robot <-> merger link, applied to each direction on its own.

    cap_bytes_per_s: payload + per-message overhead per sim second; 0 means unlimited.
    loss: probability that a message is lost (independent, seeded from the run seed).
    latency_s: sim time from send to delivery.
    range_m: the robot is reachable within this distance of the base station (0: anywhere).
    line_of_sight: the robot is reachable only if no wall of the truth raster is between.
    base: base station (x [m], y [m]) in the world frame; empty: the first robot's start.
    overhead_bytes: bytes per message counted against the cap beyond the payload.
    drain_s: at the end of a run, the sim time allowed for the links to flush (robots stop
        mapping; a perfect link flushes in a publish period).
    return_after_s: a robot out of reach with unsent cells drives back to where it last had
        the link when its goal is done, or after this long out of reach (0: never returns).
    hold_pending_cells, hold_max_s: back in reach it waits until at most this many cells are
        pending (a standing robot's sensor noise keeps changing a few) or this long.
    """

    cap_bytes_per_s: float = 0.0
    loss: float = 0.0
    latency_s: float = 0.0
    range_m: float = 0.0
    line_of_sight: bool = False
    base: tuple[float, ...] = ()
    overhead_bytes: float = ZENOH_TCP_OVERHEAD_BYTES
    drain_s: float = 120.0
    return_after_s: float = 120.0
    hold_pending_cells: int = 5000
    hold_max_s: float = 30.0

    def __post_init__(self) -> None:
        for name in (
            "cap_bytes_per_s",
            "latency_s",
            "range_m",
            "overhead_bytes",
            "drain_s",
            "return_after_s",
            "hold_max_s",
        ):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"link.{name} must be >= 0 and finite, got {v!r}")
        if self.hold_pending_cells < 0:
            raise ValueError(f"link.hold_pending_cells must be >= 0, got {self.hold_pending_cells}")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"link.loss must be in [0, 1), got {self.loss!r}")
        if self.base and len(self.base) != 2:
            raise ValueError(f"link.base must be [x, y] in metres or empty, got {self.base!r}")
        if self.line_of_sight and self.range_m == 0:
            raise ValueError("link.line_of_sight needs link.range_m > 0 (a base station)")

    @property
    def constrained(self) -> bool:
        """Anything beyond a perfect link: the run then drains its links at the end."""
        return self.cap_bytes_per_s > 0 or self.loss > 0 or self.latency_s > 0 or self.range_m > 0

    @property
    def has_reachability(self) -> bool:
        """The sim publishes link states (a range is set)."""
        return self.range_m > 0

    def cap(self) -> float | None:
        """Bytes per sim second, or None when unlimited."""
        return self.cap_bytes_per_s if self.cap_bytes_per_s > 0 else None


PERFECT_LINK = LinkConfig()


@dataclass
class _InAir:
    deliver_tick: int
    channel: str
    payload: bytes


@dataclass
class LinkSender:
    """One direction of one link, stepped in sim ticks.

    The budget is a token bucket one second deep whose tokens come back one second after they
    are spent: within any window of one second of sim time at most cap bytes (payload plus
    overhead per message) go out, so no second of a run exceeds the cap, and a message larger
    than one second of the rate can never be sent (senders split what they send to fit).
    """

    config: LinkConfig
    tick_s: float
    rng: np.random.Generator
    reachable: bool = True
    _spent: deque = field(default_factory=deque)  # (tick, bytes) of the last second
    _in_air: deque = field(default_factory=deque)
    bytes_by_second: dict[int, float] = field(default_factory=dict)  # payload + overhead
    sent_messages: int = 0
    lost_messages: int = 0
    lost_in_air: int = 0  # delivered too late: the link went down first
    down_ticks: int = 0

    @classmethod
    def for_robot(
        cls, config: LinkConfig, tick_s: float, seed: int, robot_index: int, direction: int
    ) -> LinkSender:
        """A sender whose loss draws are seeded by (run seed, robot, direction)."""
        return cls(config, tick_s, np.random.default_rng([seed, robot_index, direction, 7]))

    @property
    def window_ticks(self) -> int:
        return max(1, round(1.0 / self.tick_s))

    def set_reachable(self, tick: int, reachable: bool) -> None:
        """The sim's link state for this tick; messages still in the air when the link goes
        down are lost."""
        if self.reachable and not reachable:
            self.lost_in_air += len(self._in_air)
            self._in_air.clear()
        self.reachable = reachable
        if not reachable:
            self.down_ticks += 1

    def room(self, tick: int) -> float:
        """Bytes (payload + overhead) that may be sent at this tick; inf when uncapped."""
        if not self.reachable:
            return 0.0
        cap = self.config.cap()
        if cap is None:
            return math.inf
        while self._spent and self._spent[0][0] <= tick - self.window_ticks:
            self._spent.popleft()
        return cap - sum(n for _, n in self._spent)

    def cost(self, payload_bytes: int) -> float:
        """What one message of payload_bytes takes from the budget."""
        return payload_bytes + self.config.overhead_bytes

    def fits(self, tick: int, payload_bytes: int) -> bool:
        return self.cost(payload_bytes) <= self.room(tick)

    def send(self, tick: int, channel: str, payload: bytes) -> None:
        """Hand one message to the link (it must fit); it is delivered after the latency
        unless the seeded loss draw drops it."""
        cost = self.cost(len(payload))
        if cost > self.room(tick):
            raise ValueError(
                f"a {channel} message of {len(payload)} B does not fit the link "
                f"now ({self.room(tick):.0f} B of room)"
            )
        if self.config.cap() is not None:
            self._spent.append((tick, cost))
        second = int(tick * self.tick_s + 1e-9)
        self.bytes_by_second[second] = self.bytes_by_second.get(second, 0.0) + cost
        self.sent_messages += 1
        if self.config.loss > 0 and self.rng.random() < self.config.loss:
            self.lost_messages += 1
            return
        latency = round(self.config.latency_s / self.tick_s)
        self._in_air.append(_InAir(tick + latency, channel, payload))

    def due(self, tick: int) -> list[tuple[str, bytes]]:
        """Messages that arrive at this tick, in the order they were sent."""
        out = []
        while self._in_air and self._in_air[0].deliver_tick <= tick:
            m = self._in_air.popleft()
            out.append((m.channel, m.payload))
        return out

    def max_second_bytes(self) -> float:
        return max(self.bytes_by_second.values(), default=0.0)

    def facts(self) -> dict:
        """Counts for the node's output file."""
        return {
            "sent_messages": self.sent_messages,
            "lost_messages": self.lost_messages,
            "lost_in_air": self.lost_in_air,
            "down_ticks": self.down_ticks,
            "max_second_bytes": round(self.max_second_bytes(), 1),
            "bytes_by_second": {
                str(s): round(b, 1) for s, b in sorted(self.bytes_by_second.items())
            },
        }


@dataclass
class Budget:
    """What a sender may still put on its link this tick: bytes (payload + overhead each)."""

    bytes: float
    overhead_bytes: float = 0.0

    def payload_room(self) -> float:
        """The largest payload one more message may have."""
        return self.bytes - self.overhead_bytes

    def take(self, payload_bytes: int) -> bool:
        """Reserve room for one message; False (and nothing reserved) if it does not fit."""
        cost = payload_bytes + self.overhead_bytes
        if cost > self.bytes:
            return False
        self.bytes -= cost
        return True

    @classmethod
    def of(cls, sender: LinkSender, tick: int) -> Budget:
        return cls(sender.room(tick), sender.config.overhead_bytes)


class Outbox:
    """What the merger still has to tell one robot: the seqs to acknowledge and its newest
    goal. Both wait here while the downlink has no room, so nothing queues without bound."""

    def __init__(self, robot: str):
        self.robot = robot
        self.acks: list[int] = []
        self.goal: Goal | None = None

    def put(self, channel: str, msg) -> None:
        if channel == "ack":
            self.acks += msg.seqs.tolist()
        else:
            self.goal = msg  # a newer goal replaces one never sent

    def take(self, tick: int, budget: Budget) -> list[tuple[str, bytes]]:
        """Encoded messages that fit the budget, acks first; the rest stays."""
        out = []
        n = len(self.acks)
        while n > 0:  # as many of the oldest seqs as fit
            payload = Ack(self.robot, tick, np.array(self.acks[:n], dtype=np.int64)).encode()
            if budget.take(len(payload)):
                out.append(("ack", payload))
                self.acks = self.acks[n:]
                break
            n //= 2
        if self.goal is not None:
            payload = self.goal.encode()
            if budget.take(len(payload)):
                out.append(("goal", payload))
                self.goal = None
        return out
