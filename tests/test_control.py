"""Pause and resume of a running fleet (fleetmap pause / resume): the merger stops every robot
and assigns nothing until it resumes, then exploration goes on; only the run's operator may
send it (the run's own passwords and access rules)."""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import pytest

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.sim]


def test_a_paused_fleet_stands_and_a_resumed_one_explores_on(tmp_path, fleetmap_cli):
    out = tmp_path / "run"
    # Paced to the wall clock, so the pause lands mid-run on any machine.
    proc = fleetmap_cli(
        "run", "--robots", "2", "--max-sim-time", "25", "--realtime", "--out", str(out), "--quiet"
    )
    fleetmap_cli.wait_ready(out)
    time.sleep(4.0)
    paused = fleetmap_cli("pause", str(out))
    assert "exploration paused" in fleetmap_cli.finish(paused, 60)
    time.sleep(6.0)
    resumed = fleetmap_cli("resume", str(out))
    assert "exploration resumed" in fleetmap_cli.finish(resumed, 60)
    text = fleetmap_cli.finish(proc)
    assert proc.returncode == 0, text[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert 4.0 <= m["paused_s"] <= 10.0
    goals = list(csv.DictReader(open(out / "nodes" / "goals.csv")))
    stops = [float(g["t_s"]) for g in goals if g["event"] == "paused"]
    assert stops, goals
    t_pause = min(stops)
    t_resume = t_pause + m["paused_s"]
    during = [g for g in goals if g["event"] == "sent" and t_pause <= float(g["t_s"]) < t_resume]
    assert during == []
    assert [g for g in goals if g["event"] == "sent" and float(g["t_s"]) >= t_resume]
    with np.load(out / "nodes" / "trajectories.npz") as z:
        for r in ("r0", "r1"):
            poses = z[r]
            a, b = round(t_pause / 0.1) + 5, round(t_resume / 0.1)  # stopping takes a moment
            assert np.hypot(*np.diff(poses[a:b, :2], axis=0).T).sum() < 0.05, r
    late = fleetmap_cli("pause", str(out), "--wait", "2")  # the run is over: nobody listens
    said = fleetmap_cli.finish(late, 60)
    assert late.returncode != 0 and "is run" in said and "still going" in said, said
