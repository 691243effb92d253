"""Byte accounting per robot, channel and direction, and counts of dropped bad messages."""

from __future__ import annotations

import logging
from collections import Counter, defaultdict

from fleetmap.transport.keys import FLEET_DOWN, FLEET_UP

log = logging.getLogger(__name__)

# Zenoh bytes per message on TCP beyond the payload, measured once here with
# transport.overhead.measure_overhead (messages 2 ms apart: 13.0; a burst batches them: 6.0).
# `fleetmap bench` measures it again.
ZENOH_TCP_OVERHEAD_BYTES = 13.0


class ByteCounter:
    """Payload bytes and message counts keyed by (robot, channel, direction).

    direction is "up" (agent -> merger) or "down" (merger -> agent) for fleet channels and
    "other" for everything else (scan, cmd, clock, tick markers, map stream).
    """

    def __init__(self) -> None:
        self.bytes: Counter = Counter()
        self.messages: Counter = Counter()

    def add(self, robot: str, channel: str, n_bytes: int) -> None:
        key = (robot, channel, direction_of(channel))
        self.bytes[key] += n_bytes
        self.messages[key] += 1

    def fleet_bytes(self, direction: str) -> dict[str, int]:
        """Payload bytes per robot in one direction ("up", "down" or "other")."""
        return _per_robot(self.bytes, direction)

    def fleet_messages(self, direction: str) -> dict[str, int]:
        """Messages per robot in one direction."""
        return _per_robot(self.messages, direction)

    def by_channel(self) -> dict[str, dict[str, int]]:
        """{"<robot>/<channel>": {"bytes": B, "messages": M}} for every key counted."""
        return {
            f"{r}/{c}": {"bytes": self.bytes[(r, c, d)], "messages": self.messages[(r, c, d)]}
            for (r, c, d) in sorted(self.bytes)
        }


def _per_robot(counts: Counter, direction: str) -> dict[str, int]:
    out: dict[str, int] = defaultdict(int)
    for (robot, _, d), n in counts.items():
        if d == direction:
            out[robot] += n
    return dict(out)


def direction_of(channel: str) -> str:
    if channel in FLEET_UP:
        return "up"
    if channel in FLEET_DOWN:
        return "down"
    return "other"


class BadMessages:
    """Counts dropped messages by reason and logs each once per reason per 100."""

    def __init__(self, node: str) -> None:
        self.node = node
        self.by_reason: Counter = Counter()

    def failed(self, key: str, error: Exception) -> None:
        """A message that passed its decoder but broke its handler: counted as
        "handler_error", logged with its traceback once per 100, dropped; the node goes on."""
        self.by_reason["handler_error"] += 1
        if self.by_reason["handler_error"] % 100 == 1:
            log.error(
                "%s: handling a message on %s failed [%d so far]",
                self.node,
                key,
                self.by_reason["handler_error"],
                exc_info=error,
            )

    def drop(self, key: str, reason: str, detail: str) -> None:
        self.by_reason[reason] += 1
        if self.by_reason[reason] % 100 == 1:
            log.warning(
                "%s dropped a bad message on %s (%s): %s [%d so far]",
                self.node,
                key,
                reason,
                detail,
                self.by_reason[reason],
            )


def add_facts(before: dict, after: dict, state_facts: tuple[str, ...] = ()) -> dict:
    """The facts of a node that crashed and of its restarted self as one node's: counts add
    (per robot, channel and second too), lists follow one another, a robot's loss and first
    merge keep the earlier time, a state (state_facts) is the latest."""
    out = dict(before)
    for key, b in after.items():
        a = before.get(key)
        if a is None or key in state_facts:
            out[key] = b
        elif key in ("robots_lost", "first_merge_s"):  # per robot, the earlier time
            out[key] = {**b, **a}
        elif key == "max_second_bytes":
            out[key] = max(a, b)
        elif isinstance(a, dict):
            out[key] = add_facts(a, b, state_facts)
        else:  # a count, or a list
            out[key] = a + b
    return out
