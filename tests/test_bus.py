"""Real Zenoh sessions on 127.0.0.1: a hub and two publisher processes, exact message counts."""

import subprocess
import sys
import time

import pytest

from fleetmap.transport.bus import Bus, free_tcp_port
from fleetmap.transport.keys import Keys
from fleetmap.transport.messages import PoseEstimate

pytestmark = pytest.mark.network

PUBLISHER = """
import sys, time
from fleetmap.transport.bus import Bus
from fleetmap.transport.keys import Keys
from fleetmap.transport.messages import PoseEstimate
run, hub, rid, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
keys = Keys(run)
bus = Bus(keys, rid, hub)
bus.watch_nodes()
deadline = time.monotonic() + 20
while time.monotonic() < deadline:  # wait until the subscriber is ready (its token)
    ev = bus.next_event(0.2)
    if ev is not None and ev.kind == "joined" and ev.key == "sub":
        break
for k in range(n):
    bus.publish(keys.robot(rid, "pose"), PoseEstimate(rid, k, (k, 0.0, 0.0)).encode(), rid, "pose")
bus.announce_alive()  # "done": the subscriber waits for this after the messages
time.sleep(2.0)
bus.close()
"""


def test_two_publisher_processes_deliver_every_message_exactly_once():
    port = free_tcp_port()
    hub = f"tcp/127.0.0.1:{port}"
    keys = Keys("bustest")
    bus = Bus(keys, "sub", hub, is_hub=True)
    bus.subscribe(keys.robots_all("pose"))
    bus.watch_nodes()
    bus.announce_alive()
    n = {"a": 300, "b": 150}
    procs = [
        subprocess.Popen([sys.executable, "-c", PUBLISHER, "bustest", hub, rid, str(k)])
        for rid, k in n.items()
    ]
    got = {"a": [], "b": []}
    done = set()
    deadline = time.monotonic() + 40
    try:
        while time.monotonic() < deadline and not (
            set(n) <= done and all(len(got[r]) == n[r] for r in n)
        ):
            ev = bus.next_event(0.2)
            if ev is None:
                continue
            if ev.kind == "joined":
                done.add(ev.key)
            elif ev.kind == "msg":
                m = PoseEstimate.decode(ev.payload)
                got[m.robot].append(m.tick)
    finally:
        for p in procs:
            p.wait(timeout=30)
        bus.close()
    assert got == {r: list(range(k)) for r, k in n.items()}  # all, once each, in order
    assert all(p.returncode == 0 for p in procs)


def test_a_node_waits_until_its_keys_have_subscribers():
    """wait_for_subscribers returns once a peer's subscription on the key has reached this
    session, and fails naming the keys that have none."""
    hub = f"tcp/127.0.0.1:{free_tcp_port()}"
    keys = Keys("waittest")
    host = Bus(keys, "hub", hub, is_hub=True)
    peer = Bus(keys, "r0", hub)
    try:
        with pytest.raises(RuntimeError, match="waittest/robot/r0/tick"):
            peer.wait_for_subscribers([keys.robot("r0", "tick")], timeout_s=0.5)
        host.subscribe(keys.robots_all("tick"))
        peer.wait_for_subscribers([keys.robot("r0", "tick")], timeout_s=20.0)
        peer.publish(keys.robot("r0", "tick"), b"x")
        ev = host.next_event(5.0)
        assert ev is not None and ev.key == keys.robot("r0", "tick") and ev.payload == b"x"
    finally:
        peer.close()
        host.close()


def test_the_wire_overhead_is_measured_on_the_runs_own_topology():
    """bytes per message beyond the payload, client to router on 127.0.0.1"""
    import shutil

    from fleetmap.transport.overhead import measure_overhead

    if shutil.which("ss") is None:
        pytest.skip("no ss (iproute2)")
    per_message = measure_overhead(n_messages=200, payload_bytes=60, gap_s=0.0)
    assert 1.0 < per_message < 60.0  # a few bytes of framing, not a copy of the payload
