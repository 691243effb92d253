"""Sweeps: the cartesian product of a scenario's axes, run J at a time, resumable, sharded.

A scenario TOML has a [base] table holding a run configuration ([base.run], [base.sim], ...)
and an [axes] table mapping dotted configuration keys to lists of values, e.g.

    [base.sim]
    world_size_m = [40.0, 30.0]
    [axes]
    "run.robots" = [1, 2, 4]          # a count means robots r0..r{N-1}
    "merger.strategy" = ["nearest", "greedy"]
    "run.seed" = [0, 1, 2]

A run's identity is a hash of its experiment parameters: the base and its axis values as the
scenario writes them (normalised through the config types), not versions or the git revision.
Every run has its own folder OUT/runs/<hash>/; OUT/results.csv holds one row per finished run
and is what a rerun resumes from; OUT/summary.csv gives mean, standard deviation and a 95 %
t-interval over seeds for every other combination of axes.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import logging
import math
import multiprocessing
import os
import shutil
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fleetmap.experiments.config import TABLES, RunConfig, config_from_dict
from fleetmap.experiments.environment import differences, environment_id, numeric_environment
from fleetmap.transport.settings import to_table

log = logging.getLogger(__name__)
SEED_AXIS = "run.seed"
# Fields a sweep sets per run; they are not experiment parameters.
_NOT_PARAMETERS = {"run.out_dir", "run.run_id", "run.hub", "network.credentials"}


@dataclass(frozen=True)
class Scenario:
    name: str
    base: dict[str, dict[str, Any]]
    axes: dict[str, list[Any]]
    source: str  # the TOML text, copied into every sweep folder


@dataclass(frozen=True)
class RunPoint:
    """One run of a sweep: its place in the product, axis values and full parameter tables."""

    index: int
    values: dict[str, Any]
    tables: dict[str, dict[str, Any]]
    run_hash: str


def load_scenario(path: str | Path) -> Scenario:
    """Read and check a scenario: unknown tables, keys or values are errors naming them."""
    path = Path(path)
    try:
        text = path.read_text()
        data = tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path}: cannot read scenario: {e}") from e
    return parse_scenario(data, text, path.stem, str(path))


def parse_scenario(data: dict, text: str, name: str, where: str) -> Scenario:
    for key in data:
        if key not in ("base", "axes", "meta"):
            raise ValueError(f"{where}: unknown table [{key}] (known: base, axes, meta)")
    base = data.get("base", {})
    axes = data.get("axes", {})
    if not isinstance(base, dict) or not isinstance(axes, dict):
        raise ValueError(f"{where}: [base] and [axes] must be tables")
    _normalised(base, f"{where} [base]")
    for key, values in axes.items():
        table, _, field = key.partition(".")
        if table not in TABLES or not field or "." in field:
            raise ValueError(
                f"{where}: axis {key!r} must be table.field with table one of {', '.join(TABLES)}"
            )
        if key in _NOT_PARAMETERS:
            raise ValueError(f"{where}: axis {key!r} is set by the sweep itself")
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}: axis {key!r} must be a non-empty list of values")
        for v in values:  # each value alone must make a valid configuration
            _normalised({**base, table: {**base.get(table, {}), field: v}}, f"{where} axis {key}")
    scenario = Scenario(name, base, axes, text)
    points(scenario)  # every combination must be valid too
    return scenario


def _normalised(tables: dict[str, dict[str, Any]], where: str) -> dict[str, dict[str, Any]]:
    """The tables with robot counts expanded, checked by building the RunConfig."""
    tables = {t: dict(v) for t, v in tables.items()}
    config = config_from_dict(tables, where)
    # Back to plain values through the config types (e.g. 40 -> 40.0 where a float is meant).
    return {
        t: {k: to_table(getattr(config, t))[k] for k in fields}
        for t, fields in tables.items()
        if t in TABLES
    }


def run_hash(tables: dict[str, dict[str, Any]]) -> str:
    """16 hex digits of SHA-256 over the canonical JSON of a run's parameter tables."""
    params = {
        t: {k: v for k, v in fields.items() if f"{t}.{k}" not in _NOT_PARAMETERS}
        for t, fields in tables.items()
    }
    text = json.dumps(params, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def points(scenario: Scenario) -> list[RunPoint]:
    """Every run of the scenario in a fixed order (the last axis varies fastest)."""
    keys = list(scenario.axes)
    out = []
    for index, combo in enumerate(itertools.product(*(scenario.axes[k] for k in keys))):
        tables = {t: dict(v) for t, v in scenario.base.items()}
        for key, value in zip(keys, combo, strict=True):
            table, _, field = key.partition(".")
            tables.setdefault(table, {})[field] = value
        tables = _normalised(tables, f"scenario {scenario.name} run {index}")
        out.append(RunPoint(index, dict(zip(keys, combo, strict=True)), tables, run_hash(tables)))
    hashes = [p.run_hash for p in out]
    if len(set(hashes)) != len(hashes):
        raise ValueError(
            f"scenario {scenario.name}: two combinations give the same run "
            "(an axis repeats a value)"
        )
    return out


def parse_shard(text: str) -> tuple[int, int]:
    """'K/N' -> (K, N) with 1 <= K <= N."""
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError as e:
        raise ValueError(f"--shard must be K/N, got {text!r}") from e
    if not 1 <= k <= n:
        raise ValueError(f"--shard K/N needs 1 <= K <= N, got {text!r}")
    return k, n


def shard_of(all_points: list[RunPoint], shard: tuple[int, int]) -> list[RunPoint]:
    """The K-th of N disjoint slices, dealt round robin so each slice gets every axis."""
    k, n = shard
    return [p for p in all_points if p.index % n == k - 1]


def default_jobs() -> int:
    """Runs at a time: a run is N+2 processes in lock step that keep about 1.3 cores busy, so
    one run per two cores."""
    return max(1, (os.cpu_count() or 1) // 2)


# --- running -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepResult:
    out_dir: Path
    rows: list[dict[str, Any]]
    failed: dict[str, str]  # run hash -> error

    @property
    def results_csv(self) -> Path:
        return self.out_dir / "results.csv"

    @property
    def summary_csv(self) -> Path:
        return self.out_dir / "summary.csv"


def run_sweep(
    scenario: Scenario,
    out: Path,
    jobs: int | None = None,
    shard: tuple[int, int] = (1, 1),
    progress: bool = True,
    plots: bool = True,
) -> SweepResult:
    """Run the scenario's runs that results.csv does not already hold; write the tables."""
    jobs = jobs or default_jobs()
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _claim_folder(out, scenario)
    all_points = points(scenario)
    mine = shard_of(all_points, shard)
    rows = {r["run_hash"]: r for r in read_results(out / "results.csv")}
    todo = [p for p in mine if p.run_hash not in rows]
    log.info(
        "sweep %s: %d runs in this shard, %d already done, %d to run, %d at a time",
        scenario.name,
        len(mine),
        len(mine) - len(todo),
        len(todo),
        jobs,
    )
    here = record_environment(out)
    if todo:
        warn_mixed_environments(out, list(rows.values()), here)
    failed: dict[str, str] = {}
    bar = _progress_bar(len(mine), len(mine) - len(todo)) if progress else None
    ctx = multiprocessing.get_context("spawn")  # never fork a process that may hold sessions
    with ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=_end_with_parent
    ) as pool:
        futures = {
            pool.submit(_run_point, p.tables, str(out / "runs" / p.run_hash)): p for p in todo
        }
        for fut in as_completed(futures):
            p = futures[fut]
            try:
                metrics = fut.result()
            except Exception as e:  # a failed run is reported, the sweep goes on
                failed[p.run_hash] = f"{type(e).__name__}: {e}"
                log.error("run %s %s failed: %s", p.run_hash, p.values, e)
            else:
                rows[p.run_hash] = result_row(p, metrics, f"runs/{p.run_hash}", here)
                write_results(out / "results.csv", list(scenario.axes), _ordered(rows, all_points))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    ordered = _ordered(rows, all_points)
    write_tables(out, list(scenario.axes), ordered, plots)
    _write_failed(out / "failed.json", failed)
    return SweepResult(out, ordered, failed)


def write_tables(out: Path, axes: list[str], rows: list[dict], plots: bool = True) -> None:
    """results.csv, summary.csv, the analysis tables and (with plots) OUT/plots/."""
    from fleetmap.experiments.analysis import write_analysis

    write_results(out / "results.csv", axes, rows)
    write_summary(out / "summary.csv", axes, rows)
    if rows:
        write_analysis(out, rows, axes)
    if plots:
        from fleetmap.experiments.plots import plot_sweep

        plot_sweep(out, rows, axes)


def _end_with_parent() -> None:
    """In each worker: when the sweep process dies (killed, or its terminal closed), the worker
    gets SIGTERM and exits through its run's cleanup, which kills that run's nodes; without
    this, workers would go on starting runs of a sweep nobody collects."""
    import ctypes
    import signal
    import sys

    def stop(_signum, _frame) -> None:
        raise SystemExit(1)

    signal.signal(signal.SIGTERM, stop)
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)


def _run_point(tables: dict[str, dict[str, Any]], run_dir: str) -> dict:
    """One run in a worker process: the point's configuration with its own folder."""
    from fleetmap.experiments.orchestrator import run_experiment

    logging.basicConfig(level=logging.WARNING)
    if Path(run_dir).exists():
        shutil.rmtree(run_dir)  # a run cut off by an earlier stop starts over
    tables = {t: dict(v) for t, v in tables.items()}
    tables.setdefault("run", {})["out_dir"] = run_dir
    tables["run"]["run_id"] = "sweep"
    config: RunConfig = config_from_dict(tables, run_dir)
    try:
        return run_experiment(config).metrics
    except SystemExit:  # the sweep is gone (_end_with_parent): the run's nodes are killed
        os._exit(1)


def _claim_folder(out: Path, scenario: Scenario) -> None:
    """Keep the scenario beside its results; refuse a folder that holds another scenario."""
    path = out / "scenario.toml"
    if path.exists():
        old = tomllib.loads(path.read_text())
        new = tomllib.loads(scenario.source)
        if old != new:
            raise ValueError(
                f"{out} holds the results of a different scenario ({path}); choose another --out"
            )
    else:
        path.write_text(scenario.source)


def _ordered(rows: dict[str, dict], all_points: list[RunPoint]) -> list[dict]:
    """Rows in the scenario's order; rows of other shards' points kept after them."""
    known = [rows[p.run_hash] for p in all_points if p.run_hash in rows]
    wanted = {p.run_hash for p in all_points}
    return known + [r for h, r in sorted(rows.items()) if h not in wanted]


def _progress_bar(total: int, done: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="run", desc="sweep", smoothing=0.1)


def _write_failed(path: Path, failed: dict[str, str]) -> None:
    if failed:
        path.write_text(json.dumps(failed, indent=1))
    elif path.exists():
        path.unlink()


# --- tables --------------------------------------------------------------------------------
METRIC_COLUMNS = (
    "end_reason",
    "sim_time_s",
    "max_sim_time_s",
    "coverage",
    "t90_s",
    "t95_s",
    "t99_s",
    "occ_precision",
    "wall_recall",
    "false_free",
    "bytes_up",
    "bytes_down",
    "messages_up",
    "distance_total_m",
    "distance_balance",
    "idle_total_s",
    "overlap_ratio",
    "merges_wrong",
    "collisions",
    "layers_exact",
    "seconds_over_cap",
    "lost_messages",
    "unreachable_fraction",
    "staleness_median_s",
    "drain_time_s",
    "assignment_compute_s",
    "wall_time_s",
    "realtime_factor",
)


def result_row(point: RunPoint, metrics: dict, run_dir: str, environment: str) -> dict[str, Any]:
    """One results.csv row: identity, axis values, metrics, the id of the environment that
    made it (experiments.environment)."""
    return {
        "run_hash": point.run_hash,
        **axis_cells(point),
        **metric_columns(metrics),
        "environment": environment,
        "run_dir": run_dir,
    }


# --- environments --------------------------------------------------------------------------
ENVIRONMENTS = "environments.json"  # in a sweep folder: environment id -> its numeric facts


def _read_environments(folder: Path) -> dict[str, dict]:
    path = Path(folder) / ENVIRONMENTS
    return json.loads(path.read_text()) if path.exists() else {}


def _write_environments(folder: Path, known: dict[str, dict]) -> None:
    (Path(folder) / ENVIRONMENTS).write_text(json.dumps(known, indent=1, sort_keys=True) + "\n")


def record_environment(out: Path) -> str:
    """Add this process's environment to OUT/environments.json; return its id."""
    env = numeric_environment()
    here = environment_id(env)
    known = _read_environments(out)
    if here not in known:
        known[here] = env
        _write_environments(out, known)
    return here


def warn_mixed_environments(out: Path, rows: list[dict], here: str | None) -> None:
    """Warn when rows come from environments other than here (with here None: other than the
    one most rows come from). Runs in two environments may differ in their last bits, so
    such a table mixes machines' or versions' numbers. Rows from before environments were
    recorded (no id) count as another environment."""
    counts: dict[str | None, int] = {}
    for r in rows:
        counts[r.get("environment")] = counts.get(r.get("environment"), 0) + 1
    if here is None and counts:
        here = max(counts, key=lambda k: (counts[k], k is not None, str(k)))
    known = _read_environments(out)
    for env_id, n in sorted(counts.items(), key=lambda kv: str(kv[0])):
        if env_id == here:
            continue
        if env_id is None:
            log.warning(
                "%s: %d rows were made before environments were recorded; a rerun may "
                "differ from them in its last bits",
                out,
                n,
            )
            continue
        what = (
            "; ".join(differences(known[here], known[env_id])) or "the same facts"
            if env_id in known and here in known
            else "facts not recorded here"
        )
        log.warning(
            "%s: %d rows come from environment %s, not %s (%s); runs in the two may "
            "differ in their last bits: sweep into a new folder for one environment",
            out,
            n,
            env_id,
            here,
            what,
        )


def axis_cells(point: RunPoint) -> dict[str, Any]:
    """A run's axis values as results.csv holds them: robot counts as counts, other lists as
    JSON text (as they read back from the table, so fresh and resumed rows group together)."""
    return {
        k: (len(v) if k == "run.robots" else json.dumps(v, separators=(",", ":")))
        if isinstance(v, list)
        else v
        for k, v in point.values.items()
    }


def metric_columns(m: dict) -> dict[str, Any]:
    """The flat metrics of a run's metrics.json that a results table holds."""
    distances = list(m["distance_m"].values())
    ttc = m["time_to_coverage_s"]
    q = m["map_quality"]
    return {
        "end_reason": m["end_reason"],
        "sim_time_s": m["sim_time_s"],
        "max_sim_time_s": m["max_sim_time_s"],
        "coverage": round(m["coverage"], 6),
        "t90_s": ttc["0.90"],
        "t95_s": ttc["0.95"],
        "t99_s": ttc["0.99"],
        "occ_precision": round(q["occ_precision"], 6),
        "wall_recall": round(q["wall_recall"], 6),
        "false_free": round(q["false_free"], 6),
        "bytes_up": sum(m["bytes_sent"].values()),
        "bytes_down": sum(m["bytes_received"].values()),
        "messages_up": sum(m["messages_sent"].values()),
        "distance_total_m": m["distance_total_m"],
        "distance_balance": round(min(distances) / max(distances), 6)
        if distances and max(distances) > 0
        else 1.0,
        "idle_total_s": round(sum(m["idle_time_s"].values()), 3),
        "overlap_ratio": m["overlap_ratio"],
        "merges_wrong": m["merges_wrong"],
        "collisions": sum(m["collisions"].values()),
        **link_columns(m),
        "assignment_compute_s": m["compute_s"]["assignment"],
        "wall_time_s": m["wall_time_s"],
        "realtime_factor": m["realtime_factor"],
    }


def link_columns(m: dict) -> dict[str, Any]:
    """The link columns of a run (empty for runs from before the link model)."""
    link = m.get("link")
    if link is None:
        return {}
    stale = [v["median"] for v in m["staleness_s"].values() if v["median"] is not None]
    return {
        "layers_exact": int(all(v["equal"] for v in m["layers_exact"].values())),
        "seconds_over_cap": link["seconds_over_cap"],
        "lost_messages": sum(v["lost"] for d in ("up", "down") for v in link[d].values()),
        "unreachable_fraction": round(
            float(np.mean(list(link["unreachable_fraction"].values()))), 6
        ),
        "staleness_median_s": round(float(np.mean(stale)), 3) if stale else None,
        "drain_time_s": link["drain_time_s"],
    }


def write_results(path: Path, axes: list[str], rows: list[dict]) -> None:
    columns = ["run_hash", *axes, *METRIC_COLUMNS, "environment", "run_dir"]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    tmp.replace(path)  # a stop mid-write never leaves a torn table


def read_results(path: Path) -> list[dict[str, Any]]:
    """Rows of a results.csv with numbers parsed (empty cells are None)."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if rows and "run_hash" not in rows[0]:
        raise ValueError(f"{path} is not a sweep results table (no run_hash column)")
    return [
        {k: (v or None) if k in TEXT_COLUMNS else _parse(v) for k, v in r.items()} for r in rows
    ]


TEXT_COLUMNS = ("run_hash", "environment", "run_dir")  # hex ids may look like numbers


def _parse(text: str) -> Any:
    if text == "":
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def group_key(row: dict, axes: list[str]) -> tuple:
    return tuple(row.get(a) for a in axes if a != SEED_AXIS)


def write_summary(path: Path, axes: list[str], rows: list[dict]) -> list[dict]:
    """Per combination of the non-seed axes: n, and mean, std, 95 % t-interval per metric."""
    group_axes = [a for a in axes if a != SEED_AXIS]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(group_key(r, axes), []).append(r)
    numeric = [c for c in METRIC_COLUMNS if c != "end_reason"]
    out = []
    for key, members in groups.items():
        s: dict[str, Any] = dict(zip(group_axes, key, strict=True))
        s["n"] = len(members)
        s["explored"] = sum(m["end_reason"] in ("explored", "coverage") for m in members)
        for c in numeric:
            vals = [m[c] for m in members if isinstance(m.get(c), int | float)]
            mean, std, lo, hi = mean_interval(vals)
            s.update(
                {
                    f"{c}_mean": mean,
                    f"{c}_std": std,
                    f"{c}_ci95_lo": lo,
                    f"{c}_ci95_hi": hi,
                    f"{c}_n": len(vals),
                }
            )
        out.append(s)
    columns = [*group_axes, "n", "explored"] + [
        f"{c}_{x}" for c in numeric for x in ("mean", "std", "ci95_lo", "ci95_hi", "n")
    ]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        for s in out:
            w.writerow({k: ("" if s.get(k) is None else s[k]) for k in columns})
    return out


def mean_interval(
    values: list[float], level: float = 0.95
) -> tuple[float | None, float | None, float | None, float | None]:
    """(mean, sample std, low, high) of a Student t-interval; None where n is too small."""
    from scipy import stats

    n = len(values)
    if n == 0:
        return None, None, None, None
    mean = math.fsum(values) / n
    if n == 1:
        return round(mean, 6), None, None, None
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * std / math.sqrt(n)
    return round(mean, 6), round(std, 6), round(mean - half, 6), round(mean + half, 6)


# --- several machines ----------------------------------------------------------------------
def collect(
    dirs: list[Path], out: Path, plots: bool = True, scenario: Scenario | None = None
) -> SweepResult:
    """Merge the results of sweep folders into OUT (tables and plots).

    Without a scenario the folders must hold one and the same scenario (shards). With one, they
    may hold parts of it (sub-scenarios: the same base, fewer axis values): every row must be
    one of its runs (by identity), and the merged table is that scenario's."""
    if not dirs:
        raise ValueError("--collect needs at least one sweep folder")
    sources = []
    for d in dirs:
        path = Path(d) / "scenario.toml"
        if not path.exists():
            raise ValueError(f"{d} is not a sweep folder (no scenario.toml)")
        sources.append(tomllib.loads(path.read_text()))
    if scenario is None:
        if any(s != sources[0] for s in sources[1:]):
            raise ValueError(
                "the folders hold different scenarios; collect one scenario at a "
                "time, or name the scenario they are parts of"
            )
        first = Path(dirs[0]) / "scenario.toml"
        scenario = parse_scenario(sources[0], first.read_text(), first.parent.name, str(first))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _claim_folder(out, scenario)
    rows: dict[str, dict] = {}
    all_points = points(scenario)
    wanted = {p.run_hash for p in all_points}
    known = _read_environments(out)
    for d in dirs:
        known.update(_read_environments(d))
        found = read_results(Path(d) / "results.csv")
        if foreign := [r for r in found if r["run_hash"] not in wanted]:
            raise ValueError(
                f"{d} holds {len(foreign)} runs that are not runs of scenario "
                f"{scenario.name} (first: {foreign[0]['run_hash']}); collect only "
                "parts of it"
            )
        for r in found:
            if r["run_hash"] in rows:
                continue  # the same run in two folders: the first one counts
            run_dir = Path(d) / str(r["run_dir"])
            r["run_dir"] = os.path.relpath(run_dir.resolve(), out.resolve())
            rows[r["run_hash"]] = r
    ordered = _ordered(rows, all_points)
    if known:
        _write_environments(out, known)
    warn_mixed_environments(out, ordered, None)
    write_tables(out, list(scenario.axes), ordered, plots)
    return SweepResult(out, ordered, {})
