"""Measuring Zenoh's bytes per message on TCP beyond the payload (for bandwidth reports).

A router and a client on 127.0.0.1, as every run is made (transport.network), the client
publishing; the TCP bytes the client's socket got acknowledged (read with `ss` from iproute2)
minus the payload bytes, per message.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import time

import zenoh

from fleetmap.transport.bus import free_tcp_port
from fleetmap.transport.network import OPEN, client_config, router_config


def _acked_bytes(port: int) -> int:
    out = subprocess.run(
        ["ss", "-tinH", "state", "established", f"( dport = :{port} )"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return sum(int(m) for m in re.findall(r"bytes_acked:(\d+)", out))


def measure_overhead(
    n_messages: int = 1000, payload_bytes: int = 60, gap_s: float = 0.002
) -> float:
    """Bytes on the wire per message beyond its payload; gap_s apart (0 for a burst)."""
    if shutil.which("ss") is None:
        raise RuntimeError("measuring the overhead needs `ss` (iproute2)")
    port = free_tcp_port()
    hub = f"tcp/127.0.0.1:{port}"
    key = "fleetmap/overhead/robot/r0/pose"
    received = [0]
    with (
        zenoh.open(router_config(OPEN, [hub], None, ())) as a,
        zenoh.open(client_config(OPEN, "r0", hub)) as b,
    ):
        sub = a.declare_subscriber(key, lambda _s: received.__setitem__(0, received[0] + 1))
        pub = b.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        before = _acked_bytes(port)
        payload = bytes(payload_bytes)
        for _ in range(n_messages):
            pub.put(payload)
            if gap_s:
                time.sleep(gap_s)
        while received[0] < n_messages and time.monotonic() < deadline + 30:
            time.sleep(0.01)
        time.sleep(0.3)
        after = _acked_bytes(port)
        pub.undeclare()
        sub.undeclare()
    if received[0] != n_messages:
        raise RuntimeError(f"only {received[0]} of {n_messages} messages arrived")
    return (after - before - n_messages * payload_bytes) / n_messages
