"""Whole runs: sim, merger and agents as processes over Zenoh on 127.0.0.1."""

import json

import numpy as np
import pytest

from fleetmap.experiments.api import run
from fleetmap.experiments.cli import main
from fleetmap.experiments.export import export_map
from fleetmap.experiments.metrics_schema import METRICS_SCHEMA
from fleetmap.experiments.outputs import WALL_CLOCK_KEYS
from fleetmap.experiments.scoring_cli import score_files
from fleetmap.gridmap.mapio import read_ros_map

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.sim]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e")
    return run(
        None,
        run={"robots": ["r0", "r1"], "seed": 1, "out_dir": str(out)},
        sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 400.0},
    )


def test_two_robots_explore_a_small_office_and_map_it_well(small_run):
    m = small_run.metrics
    assert m["end_reason"] == "explored"
    q = m["map_quality"]
    assert q["coverage"] >= 0.93
    assert q["occ_precision"] >= 0.9
    assert q["wall_recall"] >= 0.9
    assert q["false_free"] <= 0.01
    assert m["time_to_coverage_s"]["0.90"] is not None
    assert m["time_to_coverage_s"]["0.90"] <= m["sim_time_s"]
    # contacts with a wall stop the robot; they must stay rare (< 2 % of robot-ticks)
    assert sum(m["collisions"].values()) < 0.02 * m["ticks"] * len(m["robots"])


def test_metrics_json_holds_the_schemas_keys(small_run):
    written = json.loads((small_run.out_dir / "metrics.json").read_text())
    assert list(written) == list(METRICS_SCHEMA)


def test_all_outputs_are_written(small_run):
    out = small_run.out_dir
    for name in (
        "config.toml",
        "map.yaml",
        "map.pgm",
        "map.npz",
        "map.png",
        "map.svg",
        "truth.yaml",
        "truth.pgm",
        "metrics.json",
        "timeline.csv",
        "robots/r0.yaml",
        "robots/r1.yaml",
    ):
        assert (out / name).exists(), name
    rows = (out / "timeline.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,coverage")
    assert rows[1].startswith("0.0,")  # the merger waited for the monitor: it has tick 0
    assert len(rows) - 1 >= int(small_run.metrics["sim_time_s"]) - 1


def test_the_map_figure_shows_the_runs_facts_and_fleetmap_figure_composes_runs(small_run, tmp_path):
    import re

    from fleetmap.experiments.cli import main

    m = small_run.metrics
    svg = (small_run.out_dir / "map.svg").read_text()
    text = " ".join(re.findall(r">([^<>]+)</text>", svg))
    coverage = f"coverage {m['map_quality']['coverage']:.3f}"
    for label in (
        "occupied",
        "free",
        "unknown",
        "r0",
        "r1",
        f"{m['sim_time_s']:.1f} s sim",
        coverage,
    ):
        assert label in text, label
    assert (
        main(
            [
                "figure",
                str(small_run.out_dir),
                str(small_run.out_dir),
                "--titles",
                "a,b",
                "--out",
                str(tmp_path / "both.png"),
            ]
        )
        == 0
    )
    both = " ".join(re.findall(r">([^<>]+)</text>", (tmp_path / "both.svg").read_text()))
    assert both.count(coverage) == 2 and (tmp_path / "both.png").stat().st_size > 10_000


def test_robots_return_home_when_exploration_ends(small_run, tmp_path):
    """run.return_home: the same run, and then the robots drive back to their starts; the run
    ends once both are home and their cells are delivered."""
    from fleetmap.agents.config import AgentConfig

    home = run(
        None,
        run={"robots": ["r0", "r1"], "seed": 1, "return_home": True, "out_dir": str(tmp_path)},
        sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 400.0},
    ).metrics
    away = small_run.metrics
    assert home["end_reason"] == away["end_reason"] == "explored"
    assert home["sim_time_s"] == away["sim_time_s"]  # the same exploration
    tolerance = AgentConfig().goal_tolerance_m
    # reached on its own pose estimate: within the tolerance and that estimate's error
    assert all(d <= tolerance + 0.1 for d in home["distance_home_m"].values())
    assert max(away["distance_home_m"].values()) > 2.0  # without it they stay where they end
    assert home["link"]["drained"] and home["link"]["drain_time_s"] > 5.0
    assert all(v["equal"] for v in home["layers_exact"].values())


def test_fleetmap_score_on_the_exported_files_agrees_with_metrics(small_run):
    scored = score_files(small_run.map_yaml, small_run.out_dir, None, None, None, 0.2)
    for key, value in small_run.metrics["map_quality"].items():
        assert scored[key] == pytest.approx(value, abs=1e-12), key


def test_fleet_bytes_are_counted_the_same_at_both_ends(small_run):
    out = small_run.out_dir
    merger = json.loads((out / "nodes" / "merger.json").read_text())
    m = small_run.metrics
    assert merger["bytes_received"] == m["bytes_sent"]
    assert all(v > 0 for v in m["bytes_received"].values())
    assert sum(merger["bad_messages"].values()) == 0


def test_same_config_and_seed_give_identical_metrics(tmp_path):
    results = [
        run(
            None,
            run={"robots": ["r0", "r1"], "seed": 4, "out_dir": str(tmp_path / k)},
            sim={"world_size_m": [12.0, 8.0], "max_sim_time_s": 15.0},
        ).metrics
        for k in ("a", "b")
    ]
    a, b = ({k: v for k, v in r.items() if k not in WALL_CLOCK_KEYS} for r in results)
    assert a == b
    assert a["ticks"] == 150
    # The final flush takes a publish period; the monitor read the merger's last map update
    # of it (one every 10 ticks).
    done = 150 + round(a["link"]["drain_time_s"] / 0.1)
    assert a["link"]["drained"] and 150 < done <= 160
    for k in ("a", "b"):
        last = (tmp_path / k / "timeline.csv").read_text().splitlines()[-1]
        assert last.startswith(f"{(done - 1) // 10 * 1.0},")


def test_nodes_import_fleetmap_from_where_the_run_did_not_the_working_directory(
    tmp_path, monkeypatch
):
    shadow = tmp_path / "checkout"  # a source tree that is not the code running this test
    for package in ("fleetmap", "experiments"):
        (shadow / package).mkdir(parents=True)
        (shadow / package / "__init__.py").write_text(
            "raise ImportError('a node imported the working directory')\n"
        )
    monkeypatch.chdir(shadow)
    m = run(
        None,
        run={"robots": ["r0"], "out_dir": str(tmp_path / "out")},
        sim={"world_size_m": [12.0, 8.0], "max_sim_time_s": 3.0},
    ).metrics
    assert m["ticks"] == 30


def test_realtime_paces_the_ticks_and_changes_nothing_else(tmp_path):
    runs = [
        run(
            None,
            run={"robots": ["r0", "r1"], "seed": 4, "out_dir": str(tmp_path / k)},
            sim={"world_size_m": [12.0, 8.0], "max_sim_time_s": 6.0, "realtime": paced},
        )
        for k, paced in (("plain", False), ("paced", True))
    ]
    plain, paced = ({k: v for k, v in r.metrics.items() if k not in WALL_CLOCK_KEYS} for r in runs)
    assert plain == paced and plain["ticks"] == 60
    sim = json.loads((runs[1].out_dir / "nodes" / "sim.json").read_text())
    assert sim["loop_wall_s"] >= 5.9  # the clock of tick 59 waited for 5.9 s of wall time


def test_robots_started_apart_with_unknown_starts_are_merged_correctly(tmp_path):
    m = run(
        None,
        run={
            "robots": ["r0", "r1"],
            "seed": 2,
            "out_dir": str(tmp_path),
            "known_starts": False,
            "start_layout": "spread",
        },
        sim={"world_size_m": [16.0, 10.0], "max_sim_time_s": 500.0},
    ).metrics
    assert m["merges_wrong"] == 0 and m["merges_accepted"] == 1
    a = m["alignment"]["r1"]
    assert a["merged_at_s"] is not None and a["merged_at_s"] < m["sim_time_s"]
    assert a["error_m"] < 0.10 and a["error_rad"] < 0.0175
    assert m["end_reason"] == "explored"
    assert m["map_quality"]["coverage"] >= 0.9 and m["map_quality"]["occ_precision"] >= 0.9
    # Exported into the world frame, the map scores as the run scored it in r0's frame.
    assert m["global_frame_in_world"][2] != 0.0  # a rotated frame: r0 did not face +x
    world = tmp_path / "export" / "world.yaml"
    assert main(["export", str(tmp_path), "--out", str(world), "--frame", "world"]) == 0
    starts = list(m["true_start_poses"].values())
    assert (
        score_files(world, None, tmp_path / "truth.yaml", starts, (0.0, 0.0, 0.0), 0.2)
        == m["map_quality"]
    )
    # A robot's own map exported in its frame is the map its agent wrote.
    own = tmp_path / "export" / "r1.yaml"
    export_map(tmp_path, own, robot="r1", mode="scale")
    written = _classified_cells(read_ros_map(tmp_path / "robots" / "r1.yaml"))
    assert _classified_cells(read_ros_map(own)) == written and len(written) > 10000


def _classified_cells(m) -> set:
    """(i, j, class) of every free or occupied cell of a map, on its lattice."""
    rows, cols = np.nonzero(m.classes)
    i0, j0 = (round(v / m.resolution_m) for v in m.origin[:2])
    return set(
        zip((cols + i0).tolist(), (rows + j0).tolist(), m.classes[rows, cols].tolist(), strict=True)
    )


@pytest.fixture(scope="module")
def link_run(tmp_path_factory):
    """A capped, lossy, delayed, range-limited link on a small office."""
    out = tmp_path_factory.mktemp("e2e-link")
    return run(
        None,
        run={"robots": ["r0", "r1"], "seed": 1, "out_dir": str(out)},
        sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 150.0},
        link={"cap_bytes_per_s": 1500.0, "loss": 0.2, "latency_s": 0.2, "range_m": 6.0},
    )


def test_a_constrained_link_drains_to_layers_equal_to_the_robots_grids(link_run):
    m = link_run.metrics
    link = m["link"]
    assert link["drained"] and link["drain_time_s"] > 0
    assert all(v["equal"] for v in m["layers_exact"].values()), m["layers_exact"]
    assert link["seconds_over_cap"] == 0
    assert all(
        v["max_second_bytes"] <= 1500.0 for v in [*link["up"].values(), *link["down"].values()]
    )
    assert sum(v["lost"] for v in link["up"].values()) > 0  # losses were repaired
    assert max(link["unreachable_fraction"].values()) > 0  # robots left the range
    rows = (link_run.out_dir / "link_timeline.csv").read_text().splitlines()
    assert rows[0] == "t_s,up:r0,up:r1,down:r0,down:r1"
    assert max(float(v) for row in rows[1:] for v in row.split(",")[1:]) <= 1500.0
