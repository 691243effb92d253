"""Injected faults (run.faults, fleetmap run --faults) and robots that come and go: an agent
that crashes mid-run is dropped by the sim and the merger at the tick it went, its goal goes to
no one, nothing it mapped is lost, the others carry on; a crashed agent started again resumes
from the merger's copy of its map; a robot joins late (run.joins); a frozen agent enters again
when it wakes; a merger that crashes is started again and rebuilds the map from the agents'
snapshots. Each planned run is as reproducible as any other."""

import csv
import json
import math

import numpy as np
import pytest

from fleetmap.experiments.api import run
from fleetmap.experiments.outputs import WALL_CLOCK_KEYS
from fleetmap.transport.settings import RunSettings, crash_tick


@pytest.mark.parametrize(
    "fault, message",
    [
        ("r1", "must be NODE@SECONDS"),
        ("r1@-2", "must be NODE@SECONDS"),
        ("r1@soon", "must be NODE@SECONDS"),
        ("r7@10", "names neither the merger nor a robot"),
        ("r1@10+", "ROBOT@SECONDS\\+DOWN"),
        ("r1@10+-5", "ROBOT@SECONDS\\+DOWN"),
        ("merger@10+5", "started again at once"),
    ],
)
def test_malformed_faults_are_refused_naming_the_fault(fault, message):
    with pytest.raises(ValueError, match=f"run.faults: .*{message}"):
        RunSettings(robots=("r0", "r1"), faults=(fault,))
    with pytest.raises(ValueError, match="crashes twice"):
        RunSettings(robots=("r0", "r1"), faults=("r1@5", "r1@6"))
    assert RunSettings(robots=("r0", "r1"), faults=("r1@2.5",)).crash_times() == {"r1": 2.5}
    back = RunSettings(robots=("r0", "r1"), faults=("r1@60+30",))
    assert back.crash_times() == {"r1": 60.0} and back.return_times() == {"r1": 90.0}
    assert back.entry_ticks(0.1) == {"r1": [900]}


@pytest.mark.parametrize(
    "joins, message",
    [
        (("r1",), "must be ROBOT@SECONDS"),
        (("r1@0",), "must be ROBOT@SECONDS"),
        (("r9@5",), "names no robot of the run"),
        (("r1@5", "r1@6"), "joins twice"),
        (("r0@5", "r1@5"), "one at least starts the run"),
    ],
)
def test_malformed_joins_are_refused_naming_the_join(joins, message):
    with pytest.raises(ValueError, match=f"run.joins: .*{message}"):
        RunSettings(robots=("r0", "r1"), joins=joins)
    with pytest.raises(ValueError, match="after it crashes"):
        RunSettings(robots=("r0", "r1"), joins=("r1@50",), faults=("r1@20",))
    late = RunSettings(robots=("r0", "r1"), joins=("r1@12.5",), faults=("r1@40+10",))
    assert late.entry_ticks(0.1) == {"r1": [125, 500]}


def test_a_crash_happens_as_the_first_tick_at_or_after_its_time_begins():
    assert [crash_tick(t, 0.1) for t in (0.0, 0.3, 0.31, 15.0, 60.0)] == [0, 3, 4, 150, 600]


def _twin_runs(tmp_path, faults: list[str], joins: tuple[str, ...] = (), **tables) -> list:
    """The same 3-robot run with faults (and late joins) twice (40 s on a 14 x 10 m office);
    the second's metrics must equal the first's apart from the wall-clock fields."""
    runs = [
        run(
            None,
            run={
                "robots": ["r0", "r1", "r2"],
                "seed": 1,
                "faults": faults,
                "joins": list(joins),
                "out_dir": str(tmp_path / k),
            },
            sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 40.0},
            **tables,
        )
        for k in "ab"
    ]
    a, b = ({k: v for k, v in r.metrics.items() if k not in WALL_CLOCK_KEYS} for r in runs)
    assert a == b  # the crash happens at the same tick in every run, and so does what follows
    for r in runs:  # the monitor read the merger's last map update (one every 10 ticks)
        sim = json.loads((r.out_dir / "nodes" / "sim.json").read_text())
        done = sim["ticks"] + round(sim["drain_time_s"] / 0.1)  # ticks 0 .. done - 1
        rows = (r.out_dir / "timeline.csv").read_text().splitlines()
        assert float(rows[-1].split(",")[0]) == round((done - 1) // 10 * 1.0, 6)
        assert rows[1].startswith("0.0,")  # and the first: updates are changes since the last
    return runs


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
def test_a_crashed_agent_is_dropped_at_its_tick_and_the_others_carry_on(tmp_path):
    runs = _twin_runs(tmp_path, ["r1@15"])
    out, m = runs[0].out_dir, runs[0].metrics
    assert m["robots_lost"] == {"r1": 15.0}
    with np.load(out / "nodes" / "trajectories.npz") as z:
        gone, others = z["r1"], [z["r0"], z["r2"]]
    assert np.abs(np.diff(gone[150:], axis=0)).max() == 0.0  # r1 stands from tick 150 on
    assert np.abs(np.diff(gone[:150], axis=0)).max() > 0.0
    for poses in others:  # the others drive on
        assert np.hypot(*np.diff(poses[150:, :2], axis=0).T).sum() > 3.0
    goals = list(csv.DictReader(open(out / "nodes" / "goals.csv")))
    assert not [
        g for g in goals if g["robot"] == "r1" and float(g["t_s"]) >= 15.0 and g["event"] != "lost"
    ]
    assert [
        g for g in goals if g["robot"] != "r1" and float(g["t_s"]) > 15.0 and g["event"] == "sent"
    ]
    timeline = list(csv.DictReader(open(out / "timeline.csv")))
    after = [r for r in timeline if float(r["t_s"]) >= 16.0]
    assert after and all("r1:lost" in r["states"] for r in after)
    # Nothing r1 mapped is lost: the map covers no less after it went than before, but for
    # where r1's body stands from then on, which the others now see as an obstacle (its
    # footprint over the 14 x 10 m world's area bounds what that can take).
    before = float(timeline[14]["coverage"])  # 14 s
    body = math.pi * 0.2**2 / (14.0 * 10.0)
    assert min(float(r["coverage"]) for r in after) >= before - body
    assert float(timeline[-1]["coverage"]) > before + 0.05


def test_a_fault_naming_no_robot_of_the_run_fails_before_it_starts(tmp_path):
    with pytest.raises(ValueError, match="names neither the merger nor a robot"):
        run(None, run={"robots": ["r0", "r1"], "faults": ["r2@5"], "out_dir": str(tmp_path / "x")})
    assert not (tmp_path / "x").exists()


def test_merger_faults_are_checked():
    assert RunSettings(robots=("r0",), faults=("merger@4",)).merger_crash_time() == 4.0
    assert RunSettings(robots=("r0",), faults=("merger@4",)).crash_times() == {}
    with pytest.raises(ValueError, match="crashes twice"):
        RunSettings(robots=("r0",), faults=("merger@4", "merger@9"))
    with pytest.raises(ValueError, match="'scan' encoding sends no maps"):
        RunSettings(robots=("r0",), faults=("merger@4",), encoding="scan")


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
@pytest.mark.parametrize("send_submaps", [False, True], ids=["map", "submaps"])
def test_a_crashed_merger_restarts_from_snapshots_and_loses_nothing(tmp_path, send_submaps):
    # A capped link (generous) drains at the end, so the final layers must equal the grids.
    runs = _twin_runs(
        tmp_path,
        ["merger@15"],
        link={"cap_bytes_per_s": 50000.0},
        agent={"send_submaps": send_submaps},
    )
    out, m = runs[0].out_dir, runs[0].metrics
    (restart,) = m["merger_restarts"]
    assert restart["time_s"] == 15.0 and min(restart["cells"].values()) > 5000
    assert all(restart["snapshot_bytes"][r] > 0 for r in m["robots"])
    assert m["robots_lost"] == {}
    assert all(v["equal"] for v in m["layers_exact"].values()), m["layers_exact"]
    timeline = list(csv.DictReader(open(out / "timeline.csv")))
    before = float(timeline[14]["coverage"])  # 14 s, the last second before the crash
    assert min(float(r["coverage"]) for r in timeline[15:]) >= before
    assert float(timeline[-1]["coverage"]) > before + 0.05  # exploration went on
    goals = list(csv.DictReader(open(out / "nodes" / "goals.csv")))
    sent_after = [g for g in goals if g["event"] == "sent" and float(g["t_s"]) >= 15.0]
    assert sent_after  # the restarted merger assigns, with goal ids going on from the old
    for r in m["robots"]:
        ids = [int(g["goal_id"]) for g in goals if g["robot"] == r and g["event"] == "sent"]
        assert ids == sorted(set(ids))
    crashed = json.loads((out / "nodes" / "merger_crashed.json").read_text())
    merger = json.loads((out / "nodes" / "merger.json").read_text())
    assert all(merger["bytes_sent"][r] > crashed["bytes_sent"][r] for r in m["robots"])


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
def test_an_agent_killed_by_hand_is_a_lost_robot_not_a_failed_run(tmp_path, fleetmap_cli):
    """SIGKILL of one agent that no fault planned: the run goes on, ends as it would, and
    writes every output; robots_lost names the robot, and its figures are None."""
    import os
    import signal

    out = tmp_path / "run"
    # The default 30 x 20 m world: one robot (or two) cannot explore it in 40 s, however
    # early the kill comes, so the run ends at max_sim_time. Each node is its own process,
    # found by its command line.
    proc = fleetmap_cli(
        "run",
        "--robots",
        "2",
        "--max-sim-time",
        "40",
        "--out",
        str(out),
        "--quiet",
        FLEETMAP_NODE_START="exec",
    )
    fleetmap_cli.wait_ready(out)
    # At once: on a fast machine the 40 s of sim time pass in about 3 s of wall time, and a
    # kill after the end would test nothing. Later, r1 may be in the start room's door, where
    # its body shuts r0 in and the run rightly ends "explored" with nothing reachable.
    pid = fleetmap_cli.agent_pid(out, "r1")
    os.kill(pid, signal.SIGKILL)
    text = fleetmap_cli.finish(proc)
    assert proc.returncode == 0, text[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["end_reason"] == "max_sim_time" and m["sim_time_s"] == pytest.approx(40.0)
    assert list(m["robots_lost"]) == ["r1"] and 0.0 <= m["robots_lost"]["r1"] < 40.0
    assert m["robots_without_outputs"] == ["r1"]
    assert m["bytes_sent"]["r1"] is None and m["bytes_sent"]["r0"] > 0
    assert m["layers_exact"]["r0"]["equal"] is not None  # r0 saved its grid, r1 none
    assert m["layers_exact"]["r1"]["equal"] is None
    for name in ("map.yaml", "map.png", "timeline.csv", "link_timeline.csv"):
        assert (out / name).exists()


def _fault_free(folder):
    """The 3-robot run of _twin_runs without faults."""
    return run(
        None,
        run={"robots": ["r0", "r1", "r2"], "seed": 1, "out_dir": str(folder / "free")},
        sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 40.0},
    )


def map_agreement(out_dir, reference_dir) -> dict:
    """replay.agreement of one run's merged map with another's, on a common window. A fault
    must leave a map that agrees with the fault-free run's to 0.95 in occupied and free cells,
    the mark a replayed map is held to (robots seen as obstacles where they stood differ
    between any two runs)."""
    from fleetmap.experiments.replay import agreement
    from fleetmap.gridmap.cells import classify
    from fleetmap.gridmap.mapio import load_npz

    maps = [load_npz(d / "map.npz") for d in (out_dir, reference_dir)]
    i0 = min(int(m["i0"]) for m in maps)
    j0 = min(int(m["j0"]) for m in maps)
    i1 = max(int(m["i0"]) + m["known"].shape[1] for m in maps)
    j1 = max(int(m["j0"]) + m["known"].shape[0] for m in maps)
    classes = []
    for m in maps:
        c = np.zeros((j1 - j0, i1 - i0), np.uint8)
        r, k = int(m["j0"]) - j0, int(m["i0"]) - i0
        h, w = m["known"].shape
        c[r : r + h, k : k + w] = classify(m["logodds"], m["known"])
        classes.append(c)
    return agreement(*classes)


def _robot_cells(out_dir, robot: str) -> int:
    """Known cells of the robot's final grid."""
    with np.load(out_dir / "robots" / f"{robot}_cells.npz") as z:
        return int((z[f"{robot}/known"] > 0).sum())


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
@pytest.mark.parametrize("send_submaps", [False, True], ids=["map", "submaps"])
def test_a_crashed_agent_started_again_resumes_from_the_mergers_copy(tmp_path, send_submaps):
    """r1@15+10: down at 15 s, back at 25 s from the merger's copy of its map and its last
    pose; nothing that reached the merger is lost, the final layers equal the grids bit for
    bit (sending submaps: the merger's copy as the map it resumed from, under its new
    submaps), and its map agrees with the fault-free run's."""
    runs = _twin_runs(tmp_path, ["r1@15+10"], agent={"send_submaps": send_submaps})
    out, m = runs[0].out_dir, runs[0].metrics
    assert m["robots_lost"] == {"r1": 15.0} and m["robots_entered"] == {"r1": [25.0]}
    assert all(v["equal"] for v in m["layers_exact"].values()), m["layers_exact"]
    facts = json.loads((out / "nodes" / "r1.json").read_text())
    (resumed,) = facts["resumed_cells"]
    assert resumed > 5000  # what the merger held of r1 at the crash
    assert _robot_cells(out, "r1") > resumed  # ... kept, and more mapped after it
    with np.load(out / "nodes" / "trajectories.npz") as z:
        r1 = z["r1"]
    assert np.abs(np.diff(r1[150:250], axis=0)).max() == 0.0  # down: it stands
    assert np.hypot(*np.diff(r1[250:, :2], axis=0).T).sum() > 2.0  # back: it drives
    estimate = np.load(out / "nodes" / "r1_trajectory.npy")
    assert estimate[0, 0] == 0 and estimate[-1, 0] >= 390  # both lives, one trajectory
    assert m["trajectory_ate_rmse_m"]["r1"] < 0.1  # the resumed pose was right
    goals = list(csv.DictReader(open(out / "nodes" / "goals.csv")))
    assert [
        g for g in goals if g["robot"] == "r1" and g["event"] == "sent" and float(g["t_s"]) >= 25
    ]
    free = _fault_free(tmp_path)
    agree = map_agreement(out, free.out_dir)
    assert agree["occupied_agreement"] >= 0.95 and agree["free_agreement"] >= 0.95, agree


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
def test_a_robot_that_joins_late_is_placed_mapped_and_assigned(tmp_path):
    runs = _twin_runs(tmp_path, [], joins=("r2@10",))
    out, m = runs[0].out_dir, runs[0].metrics
    assert m["robots_entered"] == {"r2": [10.0]} and m["robots_lost"] == {}
    assert all(v["equal"] for v in m["layers_exact"].values()), m["layers_exact"]
    with np.load(out / "nodes" / "trajectories.npz") as z:
        r2 = z["r2"]
    assert np.abs(np.diff(r2[:100], axis=0)).max() == 0.0  # not there before 10 s
    assert np.hypot(*np.diff(r2[100:, :2], axis=0).T).sum() > 3.0
    assert _robot_cells(out, "r2") > 5000
    goals = list(csv.DictReader(open(out / "nodes" / "goals.csv")))
    sent = [float(g["t_s"]) for g in goals if g["robot"] == "r2" and g["event"] == "sent"]
    assert sent and min(sent) >= 10.0
    timeline = list(csv.DictReader(open(out / "timeline.csv")))
    assert "r2:absent" in timeline[5]["states"] and "r2:absent" not in timeline[12]["states"]
    agree = map_agreement(out, _fault_free(tmp_path).out_dir)
    assert agree["occupied_agreement"] >= 0.95 and agree["free_agreement"] >= 0.95, agree


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
def test_an_agent_frozen_past_its_lease_enters_again_when_it_wakes(tmp_path, fleetmap_cli):
    """SIGSTOP of one agent for longer than its Zenoh lease (2 s here): the others drop it and
    go on; woken, it sees the run went on without it and enters again, with its own map and
    pose, and the run ends with its layer equal to its grid."""
    import os
    import signal
    import time

    (tmp_path / "lease.json5").write_text("{transport: {link: {tx: {lease: 2000}}}}\n")
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        "[run]\nrobots = 2\nseed = 1\n"
        "[sim]\nworld_size_m = [14.0, 10.0]\nmax_sim_time_s = 30.0\nrealtime = true\n"
        f'[network]\nzenoh_config = "{tmp_path / "lease.json5"}"\n'
    )
    out = tmp_path / "run"
    proc = fleetmap_cli(
        "run", "--config", str(cfg), "--out", str(out), "--quiet", FLEETMAP_NODE_START="exec"
    )
    fleetmap_cli.wait_ready(out)
    time.sleep(2.0)
    pid = fleetmap_cli.agent_pid(out, "r1")
    os.kill(pid, signal.SIGSTOP)
    time.sleep(5.0)  # past the lease: the others drop it
    os.kill(pid, signal.SIGCONT)
    text = fleetmap_cli.finish(proc)
    assert proc.returncode == 0, text[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert list(m["robots_lost"]) == ["r1"] and len(m["robots_entered"]["r1"]) == 1
    lost, back = m["robots_lost"]["r1"], m["robots_entered"]["r1"][0]
    assert 0 < lost < back < 30.0
    assert m["robots_without_outputs"] == []
    assert all(v["equal"] for v in m["layers_exact"].values()), m["layers_exact"]
    with np.load(out / "nodes" / "trajectories.npz") as z:
        r1 = z["r1"]
    k = round(back / 0.1)
    assert np.hypot(*np.diff(r1[k:, :2], axis=0).T).sum() > 1.0  # it drives again
    free = run(
        None,
        run={"robots": ["r0", "r1"], "seed": 1, "out_dir": str(tmp_path / "free")},
        sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 30.0},
    )
    agree = map_agreement(out, free.out_dir)
    assert agree["occupied_agreement"] >= 0.95 and agree["free_agreement"] >= 0.95, agree
