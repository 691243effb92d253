"""The orchestrator's parts that need no Zenoh session: how far the monitor reads the merger's
map stream, and where a run's hub port comes from."""

import socket
import subprocess
import sys
import time

from fleetmap.experiments import orchestrator
from fleetmap.experiments.orchestrator import _MapStream
from fleetmap.transport import bus
from fleetmap.transport.bus import HUB_PORTS_FROM, ephemeral_ports_from, free_tcp_port


def _process(seconds: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", f"import time; time.sleep({seconds})"])


def test_the_monitor_reads_to_the_last_map_update_the_end_clock_implies():
    merger = _process(30.0)
    try:
        stream = _MapStream(map_every=10)
        assert stream.read_out(merger)  # no end clock: a run that broke off, nothing to wait for
        stream.ends_after(400)  # ticks 0 .. 399 done: updates of 0, 10, .., 390
        assert stream.last == 390
        stream.handled = 380
        assert not stream.read_out(merger)
        stream.handled = 390
        assert stream.read_out(merger)
        for ticks, last in ((395, 390), (391, 390), (1, 0), (10, 0), (11, 10)):
            stream.ends_after(ticks)
            assert stream.last == last, ticks
    finally:
        merger.kill()
        merger.wait()


def test_an_update_lost_with_the_merger_is_waited_for_only_so_long(monkeypatch):
    monkeypatch.setattr(orchestrator, "MAP_TAIL_LIMIT_S", 0.3)
    merger = _process(0.0)
    merger.wait()
    stream = _MapStream(map_every=10, handled=370)
    stream.ends_after(400)
    start = time.monotonic()
    assert not stream.read_out(merger)
    while not stream.read_out(merger):
        assert time.monotonic() - start < 5.0
        time.sleep(0.05)
    assert time.monotonic() - start >= 0.3


def test_hub_ports_lie_below_the_ephemeral_range_and_are_free(monkeypatch):
    top = ephemeral_ports_from()
    assert HUB_PORTS_FROM < top <= 65535
    for _ in range(50):  # no node's own listener (port 0) can be given a hub's port
        port = free_tcp_port()
        assert HUB_PORTS_FROM <= port < top
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        busy = taken.getsockname()[1]
        taken.listen()
        draws = iter([busy, HUB_PORTS_FROM + 7])
        monkeypatch.setattr(bus.random, "randrange", lambda lo, hi: next(draws))
        assert free_tcp_port() == HUB_PORTS_FROM + 7  # the port in use was passed over
