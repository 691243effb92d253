"""Injected faults (run.faults, fleetmap run --faults): an agent that crashes mid-run is dropped
by the sim and the merger at the tick it went, its goal goes to no one, nothing it mapped is
lost, the others carry on; a merger that crashes is started again and rebuilds the map from the
agents' snapshots. Either run is as reproducible as any other."""

import csv
import json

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
    ],
)
def test_malformed_faults_are_refused_naming_the_fault(fault, message):
    with pytest.raises(ValueError, match=f"run.faults: .*{message}"):
        RunSettings(robots=("r0", "r1"), faults=(fault,))
    with pytest.raises(ValueError, match="crashes twice"):
        RunSettings(robots=("r0", "r1"), faults=("r1@5", "r1@6"))
    assert RunSettings(robots=("r0", "r1"), faults=("r1@2.5",)).crash_times() == {"r1": 2.5}


def test_a_crash_happens_as_the_first_tick_at_or_after_its_time_begins():
    assert [crash_tick(t, 0.1) for t in (0.0, 0.3, 0.31, 15.0, 60.0)] == [0, 3, 4, 150, 600]


def _twin_runs(tmp_path, faults: list[str], **tables) -> list:
    """The same 3-robot run with faults twice (40 s on a 14 x 10 m office); the second's
    metrics must equal the first's apart from the wall-clock fields."""
    runs = [
        run(
            None,
            run={
                "robots": ["r0", "r1", "r2"],
                "seed": 1,
                "faults": faults,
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
    # Nothing r1 mapped is lost: the map covers no less after it went than before.
    before = float(timeline[14]["coverage"])  # 14 s
    assert min(float(r["coverage"]) for r in after) >= before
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
def test_a_crashed_merger_restarts_from_snapshots_and_loses_nothing(tmp_path):
    # A capped link (generous) drains at the end, so the final layers must equal the grids.
    runs = _twin_runs(tmp_path, ["merger@15"], link={"cap_bytes_per_s": 50000.0})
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
    import subprocess
    import time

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
    sim_log = out / "logs" / "sim.log"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (
        sim_log.exists() and "nodes ready" in sim_log.read_text()
    ):
        time.sleep(0.2)
    # Soon after the start: on a fast machine the 40 s of sim time pass in about 3 s of wall
    # time, and a kill after the end would test nothing.
    time.sleep(0.3)
    pids = subprocess.run(
        ["pgrep", "-f", f"agent --config {out}/config.toml --id r1"], capture_output=True, text=True
    ).stdout.split()
    assert len(pids) == 1
    os.kill(int(pids[0]), signal.SIGKILL)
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
