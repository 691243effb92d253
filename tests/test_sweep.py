"""Scenario files, run identity, shards, statistics, and real sweeps (resume, --jobs, collect)."""

import json
import math
import os
import tomllib
from pathlib import Path

import pytest

from fleetmap.experiments.analysis import paired_differences, paired_table, speedup
from fleetmap.experiments.outputs import WALL_CLOCK_KEYS
from fleetmap.experiments.plots import _labels, speedup_plot
from fleetmap.experiments.sweep import (
    axis_cells,
    collect,
    group_key,
    load_scenario,
    mean_interval,
    parse_scenario,
    parse_shard,
    points,
    read_results,
    run_sweep,
    shard_of,
    write_results,
)

SCENARIOS = Path(__file__).resolve().parent.parent / "experiments" / "scenarios"


def scenario(text: str, name: str = "t"):
    return parse_scenario(tomllib.loads(text), text, name, name)


BASE = """
[base.run]
robots = 2
[base.sim]
world_size_m = [12.0, 8.0]
max_sim_time_s = 10.0
"""


def test_unknown_keys_tables_and_bad_axes_are_errors_naming_them():
    with pytest.raises(ValueError, match="sim.wrold"):
        scenario(BASE + '[axes]\n"sim.wrold" = ["maze"]\n')
    with pytest.raises(ValueError, match="unknown key 'sim.bogus'"):
        scenario(BASE.replace("[base.sim]", "[base.sim]\nbogus = 1") + "[axes]\n")
    with pytest.raises(ValueError, match=r"\[extra\]"):
        scenario(BASE + "[extra]\nx = 1\n")
    with pytest.raises(ValueError, match="table.field"):
        scenario(BASE + '[axes]\n"seed" = [1]\n')
    with pytest.raises(ValueError, match="non-empty list"):
        scenario(BASE + '[axes]\n"run.seed" = 3\n')
    with pytest.raises(ValueError, match="merger.strategy"):
        scenario(BASE + '[axes]\n"merger.strategy" = ["greedy", "nope"]\n')
    with pytest.raises(ValueError, match="set by the sweep"):
        scenario(BASE + '[axes]\n"run.out_dir" = ["a", "b"]\n')


def test_points_are_the_cartesian_product_with_stable_identities():
    s = scenario(
        BASE + '[axes]\n"run.robots" = [1, 3]\n"merger.strategy" = ["nearest", '
        '"greedy", "gain"]\n"run.seed" = [0, 1]\n'
    )
    pts = points(s)
    assert len(pts) == 12 and [p.index for p in pts] == list(range(12))
    assert pts[0].tables["run"]["robots"] == ["r0"]
    assert pts[-1].tables["run"]["robots"] == ["r0", "r1", "r2"]
    assert len({p.run_hash for p in pts}) == 12
    # The same parameters written another way give the same identity (40 vs 40.0, order).
    other = scenario(
        '[axes]\n"run.seed" = [0, 1]\n"merger.strategy" = ["nearest", "greedy", '
        '"gain"]\n"run.robots" = [1, 3]\n[base.sim]\nmax_sim_time_s = 10\n'
        "world_size_m = [12, 8]\n[base.run]\nrobots = 2\n"
    )
    assert {p.run_hash for p in points(other)} == {p.run_hash for p in pts}
    changed = scenario(
        BASE.replace("10.0", "11.0") + '[axes]\n"run.robots" = [1, 3]\n'
        '"merger.strategy" = ["nearest", "greedy", "gain"]\n"run.seed" = [0, 1]\n'
    )
    assert not {p.run_hash for p in points(changed)} & {p.run_hash for p in pts}


def test_list_valued_axes_group_the_same_fresh_and_read_back(tmp_path):
    s = scenario(
        BASE + '[axes]\n"run.faults" = [[], ["r1@5"]]\n"run.robots" = [2, 3]\n"run.seed" = [0, 1]\n'
    )
    rows = [{"run_hash": p.run_hash, **axis_cells(p)} for p in points(s)]
    assert {r["run.faults"] for r in rows} == {"[]", '["r1@5"]'}
    assert {r["run.robots"] for r in rows} == {2, 3}
    write_results(tmp_path / "results.csv", list(s.axes), rows)
    back = read_results(tmp_path / "results.csv")
    assert [group_key(r, list(s.axes)) for r in back] == [group_key(r, list(s.axes)) for r in rows]
    assert len({group_key(r, list(s.axes)) for r in back}) == 4  # seeds pooled


def test_shards_are_disjoint_and_cover_the_sweep():
    s = scenario(BASE + '[axes]\n"run.seed" = [0, 1, 2, 3, 4, 5, 6]\n')
    pts = points(s)
    slices = [shard_of(pts, (k, 3)) for k in (1, 2, 3)]
    hashes = [p.run_hash for sl in slices for p in sl]
    assert sorted(hashes) == sorted(p.run_hash for p in pts) and len(set(hashes)) == 7
    assert [len(sl) for sl in slices] == [3, 2, 2]
    for bad in ("0/3", "4/3", "2", "a/b"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)


def test_mean_interval_is_the_student_t_interval():
    mean, std, lo, hi = mean_interval([1.0, 2.0, 3.0])
    half = 4.302652729911275 * 1.0 / math.sqrt(3)  # t(0.975, 2)
    assert (mean, std) == (2.0, 1.0)
    assert lo == pytest.approx(2.0 - half, abs=1e-6) and hi == pytest.approx(2.0 + half, abs=1e-6)
    assert mean_interval([4.0])[0] == 4.0 and mean_interval([4.0])[2] is None


def test_speedup_and_paired_differences_per_seed():
    axes = ["run.robots", "merger.strategy", "run.seed"]
    t95 = {
        (1, "greedy", 0): 400,
        (1, "greedy", 1): 600,
        (2, "greedy", 0): 200,
        (2, "greedy", 1): None,
        (1, "nearest", 0): 420,
        (1, "nearest", 1): 640,
        (2, "nearest", 0): 250,
        (2, "nearest", 1): 500,
    }
    rows = [
        {
            "run.robots": n,
            "merger.strategy": s,
            "run.seed": seed,
            "t95_s": t,
            "max_sim_time_s": 1000.0,
        }
        for (n, s, seed), t in t95.items()
    ]
    table = {(r["merger.strategy"], r["robots"]): r for r in speedup(rows, axes)}
    # greedy at 2 robots: 400/200 = 2.0 and 600/1000 (never reached: max sim time) = 0.6
    assert table[("greedy", 2)]["speedup_t95_mean"] == pytest.approx(1.3)
    assert table[("greedy", 2)]["per_seed"] == "0:2.000 1:0.600"
    assert table[("greedy", 1)]["speedup_t95_mean"] == 1.0
    diffs = {(r["run.robots"], r["strategy"]): r for r in paired_differences(rows, axes, "nearest")}
    # 2 robots: greedy - nearest = 200 - 250 = -50 and 1000 - 500 = +500
    assert diffs[(2, "greedy")]["diff_t95_mean_s"] == pytest.approx(225.0)
    assert diffs[(2, "greedy")]["excludes_0"] is False
    assert diffs[(1, "greedy")]["diff_t95_mean_s"] == pytest.approx(-30.0)
    # Without 1-robot runs there is no speedup, and no empty speedup plot.
    no_single = [r for r in rows if r["run.robots"] != 1]
    assert speedup(no_single, axes) == []
    assert speedup_plot(Path("unused"), no_single, axes, ["merger.strategy"]) is None


def test_paired_differences_on_other_metrics_and_in_one_long_table():
    axes = ["run.robots", "merger.strategy", "run.seed"]
    runs = {
        ("greedy", 0): (300.0, 410.0, 120.0),
        ("greedy", 1): (1000.0, 1000.0, 900.0),
        ("nearest", 0): (350.0, 500.0, 150.0),
        ("nearest", 1): (800.0, 1000.0, 700.0),
    }
    rows = [
        {
            "run.robots": 4,
            "merger.strategy": s,
            "run.seed": seed,
            "t90_s": t90,
            "t95_s": None if end == 1000.0 else end - 10.0,
            "t99_s": None,
            "sim_time_s": end,
            "distance_total_m": dist,
            "max_sim_time_s": 1000.0,
        }
        for (s, seed), (t90, end, dist) in runs.items()
    ]
    end = paired_differences(rows, axes, "nearest", "end")[0]
    # greedy - nearest: 410 - 500 = -90 and 1000 - 1000 = 0
    assert end["diff_end_mean_s"] == pytest.approx(-45.0) and end["seeds"] == 2
    distance = paired_differences(rows, axes, "nearest", "distance")[0]
    assert distance["diff_distance_mean_m"] == pytest.approx((-30.0 + 200.0) / 2)
    table = {r["metric"]: r for r in paired_table(rows, axes, "nearest")}
    assert set(table) == {"t90", "t95", "t99", "end", "distance"}
    assert table["t90"]["diff_mean"] == pytest.approx((-50.0 + 200.0) / 2)
    assert table["t95"]["diff_mean"] == pytest.approx((400.0 - 490.0 + 0.0) / 2)
    assert table["t99"]["diff_mean"] == 0.0  # neither ever reached 99 %: both count 1000 s
    assert table["distance"]["unit"] == "m" and table["end"]["unit"] == "s"
    rows[1]["distance_total_m"] = None  # greedy seed 1 failed: that seed is left out
    distance = paired_differences(rows, axes, "nearest", "distance")[0]
    assert distance["seeds"] == 1 and distance["diff_distance_mean_m"] == pytest.approx(-30.0)
    with pytest.raises(ValueError, match="unknown paired metric 'speed'"):
        paired_differences(rows, axes, "nearest", "speed")


def test_shipped_scenarios_parse():
    for path in sorted(SCENARIOS.glob("*.toml")):
        s = load_scenario(path)
        assert points(s), path.name
    scaling = load_scenario(SCENARIOS / "scaling.toml")
    assert len(points(scaling)) == 80


TINY = """
[base.run]
robots = 2
stop_at_coverage = 0.6
[base.sim]
world_size_m = [10.0, 8.0]
max_sim_time_s = 25.0
[axes]
"merger.strategy" = ["greedy", "hungarian"]
"run.seed" = [3]
"""


def _metrics(folder: Path, rows: list[dict]) -> list[dict]:
    out = []
    for r in rows:
        m = json.loads((folder / r["run_dir"] / "metrics.json").read_text())
        out.append({k: v for k, v in m.items() if k not in WALL_CLOCK_KEYS})
    return out


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
def test_sweeps_are_bit_identical_across_jobs_node_starts_resume_and_collect(
    tmp_path, monkeypatch, caplog, older_cpus
):
    s = scenario(TINY, "tiny")
    one = run_sweep(s, tmp_path / "one", jobs=1, progress=False, plots=False)
    with monkeypatch.context() as m:  # nodes as their own interpreters, not forked
        m.setenv("FLEETMAP_NODE_START", "exec")
        two = run_sweep(s, tmp_path / "two", jobs=2, progress=False)
    assert not one.failed and len(one.rows) == 2
    assert _metrics(one.out_dir, one.rows) == _metrics(two.out_dir, two.rows)
    for r in one.rows:  # the coverage stop ends a run one map period after the crossing
        folder = one.out_dir / r["run_dir"]
        m = json.loads((folder / "metrics.json").read_text())
        assert m["end_reason"] == "coverage"
        rows = [line.split(",") for line in (folder / "timeline.csv").read_text().splitlines()]
        crossing = next(float(t) for t, cov, *_ in rows[1:] if float(cov) >= 0.6)
        assert m["sim_time_s"] == pytest.approx(crossing + 1.1)
    assert (two.out_dir / "plots" / "coverage_over_time.png").stat().st_size > 10_000
    # Resume: nothing left to run, the table is unchanged.
    stamp = (one.out_dir / "runs" / one.rows[0]["run_hash"] / "metrics.json").stat().st_mtime_ns
    again = run_sweep(s, one.out_dir, jobs=1, progress=False, plots=False)
    assert again.rows == one.rows
    assert (
        one.out_dir / "runs" / one.rows[0]["run_hash"] / "metrics.json"
    ).stat().st_mtime_ns == stamp
    # Two shards on two machines, collected: the same table as the single sweep. The second
    # "machine" is this one computing as an older CPU (tests/test_machine_independence.py).
    a = run_sweep(s, tmp_path / "a", jobs=1, shard=(1, 2), progress=False, plots=False)
    with monkeypatch.context() as m:
        for k, v in older_cpus[0].items():
            m.setenv(k, v)
        b = run_sweep(s, tmp_path / "b", jobs=1, shard=(2, 2), progress=False, plots=False)
    assert len(a.rows) == len(b.rows) == 1
    assert a.rows[0]["environment"] == one.rows[0]["environment"] != b.rows[0]["environment"]
    caplog.clear()
    merged = collect([a.out_dir, b.out_dir], tmp_path / "all", plots=False)
    mixed = [r.getMessage() for r in caplog.records if "environment" in r.getMessage()]
    # Which of the two is "here" depends on the ids' order; this machine's own setting may be
    # unset or name a core.
    here, older = str(os.environ.get("OPENBLAS_CORETYPE")), older_cpus[0]["OPENBLAS_CORETYPE"]
    assert len(mixed) == 1 and any(
        f"cpu_settings.OPENBLAS_CORETYPE: {x} -> {y}" in mixed[0]
        for x, y in ((here, older), (older, here))
    ), mixed
    assert {r["environment"] for r in read_results(merged.results_csv)} == {
        a.rows[0]["environment"],
        b.rows[0]["environment"],
    }
    assert [r["run_hash"] for r in merged.rows] == [r["run_hash"] for r in one.rows]
    assert _metrics(merged.out_dir, merged.rows) == _metrics(one.out_dir, one.rows)
    assert read_results(merged.results_csv)[0]["run_hash"] == one.rows[0]["run_hash"]
    with pytest.raises(ValueError, match="different scenario"):
        run_sweep(
            scenario(TINY.replace("25.0", "26.0"), "tiny"), one.out_dir, jobs=1, progress=False
        )
    # Parts of the scenario (one strategy each) collected under it. A part's run has the
    # identity of the same run in the whole, so the shard folders serve as the parts' folders.
    parts = []
    for shard in (a, b):
        strategy = shard.rows[0]["merger.strategy"]
        part = TINY.replace('["greedy", "hungarian"]', f'["{strategy}"]')
        assert [p.run_hash for p in points(scenario(part))] == [shard.rows[0]["run_hash"]]
        (shard.out_dir / "scenario.toml").write_text(part)
        parts.append(shard.out_dir)
    with pytest.raises(ValueError, match="different scenarios"):
        collect(parts, tmp_path / "parts", plots=False)
    whole = collect(parts, tmp_path / "parts", plots=False, scenario=s)
    assert [r["run_hash"] for r in whole.rows] == [r["run_hash"] for r in one.rows]
    assert _metrics(whole.out_dir, whole.rows) == _metrics(one.out_dir, one.rows)
    assert (whole.out_dir / "paired_vs_greedy.csv").exists()  # the tables without plots
    with pytest.raises(ValueError, match="not runs of scenario"):
        collect(
            parts,
            tmp_path / "other",
            plots=False,
            scenario=scenario(TINY.replace("[3]", "[4]"), "tiny"),
        )


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
def test_the_shipped_smoke_scenario_runs(tmp_path):
    result = run_sweep(load_scenario(SCENARIOS / "smoke.toml"), tmp_path, jobs=2, progress=False)
    assert not result.failed and len(result.rows) == 4
    for r in result.rows:
        assert r["end_reason"] in ("explored", "coverage", "max_sim_time")
        assert r["coverage"] > 0.8 and r["occ_precision"] > 0.95 and r["collisions"] == 0
    summary = (tmp_path / "summary.csv").read_text().splitlines()
    assert len(summary) == 3 and summary[0].startswith("merger.strategy,n,explored")
    for name in (
        "coverage_over_time",
        "time_to_coverage",
        "overlap",
        "distance_balance",
        "bytes_against_coverage",
    ):
        assert (tmp_path / "plots" / f"{name}.png").stat().st_size > 10_000, name


def test_mixed_environments_are_named_with_what_differs(tmp_path, caplog):
    from fleetmap.experiments.environment import environment_id, numeric_environment
    from fleetmap.experiments.sweep import record_environment, warn_mixed_environments

    here = record_environment(tmp_path)
    assert here == environment_id(numeric_environment()) and len(here) == 12
    other = json.loads((tmp_path / "environments.json").read_text())[here]
    other["packages"]["numpy"] = "1.0.0"
    other_id = environment_id(other)
    known = json.loads((tmp_path / "environments.json").read_text())
    (tmp_path / "environments.json").write_text(json.dumps({**known, other_id: other}))
    rows = [{"environment": here}] * 3 + [{"environment": other_id}] * 2 + [{}]
    caplog.clear()
    warn_mixed_environments(tmp_path, rows, here)
    texts = [r.getMessage() for r in caplog.records]
    assert len(texts) == 2  # in the order of the ids' text: find each by what it says
    before = [t for t in texts if "1 rows were made before environments were recorded" in t]
    other_rows = [t for t in texts if f"2 rows come from environment {other_id}" in t]
    assert len(before) == len(other_rows) == 1
    numpy_now = numeric_environment()["packages"]["numpy"]
    assert f"packages.numpy: {numpy_now} -> 1.0.0" in other_rows[0]
    caplog.clear()
    warn_mixed_environments(tmp_path, rows[:3], None)  # one environment: nothing to say
    assert not caplog.records


def test_plot_lines_follow_numeric_axis_values_not_their_text():
    rows = [
        {"merger.utility_weight_m": w, "merger.strategy": s}
        for w in (48.0, 12.0, 6.0, 24.0)
        for s in ("nearest", "greedy")
    ]
    assert _labels(rows, ["merger.utility_weight_m"]) == ["6.0", "12.0", "24.0", "48.0"]
    assert _labels(rows, ["merger.strategy", "merger.utility_weight_m"])[:3] == [
        "greedy 6.0",
        "greedy 12.0",
        "greedy 24.0",
    ]
    assert _labels(rows, []) == ["all"]
