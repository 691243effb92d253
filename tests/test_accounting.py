"""Byte accounting: fleet channels by direction, everything else apart."""

from fleetmap.transport.accounting import BadMessages, ByteCounter, direction_of


def test_fleet_bytes_are_split_by_direction_and_other_traffic_is_not_fleet():
    c = ByteCounter()
    for robot, channel, n in [
        ("r0", "delta", 100),
        ("r0", "pose", 20),
        ("r1", "delta", 7),
        ("r0", "goal", 30),
        ("r0", "ack", 4),
        ("r0", "scan", 1000),
        ("r0", "cmd", 50),
        ("r0", "tick", 9),
    ]:
        c.add(robot, channel, n)
    assert c.fleet_bytes("up") == {"r0": 120, "r1": 7}
    assert c.fleet_bytes("down") == {"r0": 34}
    assert c.fleet_messages("up") == {"r0": 2, "r1": 1}
    assert c.fleet_bytes("other") == {"r0": 1059}
    assert direction_of("snapshot") == "up" and direction_of("clock") == "other"
    assert c.by_channel()["r0/delta"] == {"bytes": 100, "messages": 1}


def test_a_handler_that_raises_is_counted_and_logged_once_per_hundred(caplog):
    bad = BadMessages("merger")
    for _ in range(150):
        try:
            raise KeyError("r9")
        except KeyError as e:
            bad.failed("fleetmap/x/robot/r9/pose", e)
    assert bad.by_reason == {"handler_error": 150}
    logged = [r for r in caplog.records if "handling a message" in r.getMessage()]
    assert len(logged) == 2 and logged[0].exc_info is not None  # the 1st and the 101st
