"""How a robot's map goes on the wire (--encoding): which cells each delta holds and how they
are coded. All are counted the same way (docs/concepts.md: Fleet bandwidth) and all are lossless.

| name     | cells every publish period                  | coding                          |
|----------|---------------------------------------------|---------------------------------|
| full     | the box of every known cell (status quo:    | dense int8 + known bits, raw    |
|          | nav_msgs/OccupancyGrid republished)         |                                 |
| full-z   | the same                                    | dense, zstd                     |
| patch    | the box of the changed cells                | dense, raw                      |
|          | (map_msgs/OccupancyGridUpdate)              |                                 |
| sparse   | the changed cells                           | uint32 index + value + bits     |
| sparse-z | the changed cells (default)                 | varint gaps + value + bits, zstd|
| scan     | no cells: every scan, as slam_toolbox's     | uint16 mm ranges, zstd, float32 |
|          | decentralised mode; the merger integrates   | pose (ForwardedScan); the robot |
|          |                                             | integrates the same numbers     |
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Encoding:
    name: str
    cells: str  # "changed", "changed_box", "known_box" or "scans" (no cells: the scans)
    layout: str  # "sparse" or "dense" (transport.codec)
    compressed: bool


ENCODINGS = {
    e.name: e
    for e in (
        Encoding("full", "known_box", "dense", False),
        Encoding("full-z", "known_box", "dense", True),
        Encoding("patch", "changed_box", "dense", False),
        Encoding("sparse", "changed", "sparse", False),
        Encoding("sparse-z", "changed", "sparse", True),
        Encoding("scan", "scans", "sparse", True),
    )
}
DEFAULT_ENCODING = "sparse-z"


def encoding(name: str) -> Encoding:
    if name not in ENCODINGS:
        raise ValueError(f"unknown encoding {name!r} (known: {', '.join(ENCODINGS)})")
    return ENCODINGS[name]
