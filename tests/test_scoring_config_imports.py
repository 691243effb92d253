"""Scoring on tiny explicit maps, strict configuration, and the package import table."""

import ast
from pathlib import Path

import numpy as np
import pytest

from fleetmap.experiments.config import config_from_dict, config_sets, load_config
from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.scoring import TruthRaster, reachable_area, score_classes

ROOT = Path(__file__).resolve().parent.parent


def _room():
    occ = np.zeros((30, 40), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[10:20, 20] = True  # a short inner wall
    return TruthRaster(occ, 0.05, 0, 0)


def test_a_perfect_map_scores_perfectly():
    truth = _room()
    reach = reachable_area(truth, [(0.5, 0.5)], 0.2)
    perfect = np.where(truth.occupied, OCCUPIED, FREE).astype(np.uint8)
    q = score_classes(perfect, truth, reach)
    assert q == {"coverage": 1.0, "occ_precision": 1.0, "wall_recall": 1.0, "false_free": 0.0}


def test_scores_count_what_the_design_defines():
    truth = _room()
    reach = reachable_area(truth, [(0.5, 0.5)], 0.2)
    m = np.where(truth.occupied, OCCUPIED, FREE).astype(np.uint8)
    m[:, :10] = np.where(truth.occupied[:, :10], OCCUPIED, UNKNOWN)  # left quarter unseen
    m[15, 10] = OCCUPIED  # one phantom obstacle 10 cells from any wall
    q = score_classes(m, truth, reach)
    assert q["coverage"] == pytest.approx(((m == FREE) & reach).sum() / reach.sum())
    assert q["occ_precision"] == pytest.approx(1 - 1 / (m == OCCUPIED).sum())
    assert q["false_free"] == 0.0
    m[0, 5] = FREE  # on the sealed border: inside the obstacle by less than 1 cell
    m[12, 20] = FREE  # inside the one-cell inner wall: depth 1, not counted
    assert score_classes(m, truth, reach)["false_free"] == 0.0


def test_wall_recall_counts_walls_within_two_cells_of_a_map_obstacle(willow):
    """The precomputed wall discs give what a distance transform of the map gives, walls at
    the raster's edge included, on a real floor plan with scattered map obstacles."""
    from scipy import ndimage

    from fleetmap.gridmap.scoring import Scorer

    truth, starts = willow
    scorer = Scorer(truth, reachable_area(truth, starts, 0.2))
    rng = np.random.default_rng(3)
    for share in (0.002, 0.02, 0.2):
        m = np.where(rng.random(truth.occupied.shape) < share, OCCUPIED, FREE).astype(np.uint8)
        by_edt = (scorer.walls & (ndimage.distance_transform_edt(m != OCCUPIED) <= 2)).sum()
        assert scorer.score_on_truth(m)["wall_recall"] == pytest.approx(by_edt / scorer.n_walls)
    assert 0 < scorer.n_walls


def test_unknown_config_keys_are_named(tmp_path):
    with pytest.raises(ValueError, match="unknown key 'sim.lidar_beam'"):
        config_from_dict({"sim": {"lidar_beam": 10}})
    with pytest.raises(ValueError, match=r"unknown table \[simulator\]"):
        config_from_dict({"simulator": {}})
    with pytest.raises(ValueError, match="sim.lidar_beams must be an integer"):
        config_from_dict({"sim": {"lidar_beams": "many"}})
    with pytest.raises(ValueError, match="agent.v_max_mps must be positive"):
        config_from_dict({"agent": {"v_max_mps": -1.0}})
    with pytest.raises(ValueError, match="agent.match_translation_weight"):
        config_from_dict({"agent": {"match_translation_weight": -5.0}})
    path = tmp_path / "c.toml"
    path.write_text("[run]\nseed = 5\nrobots = ['a', 'b']\n[sim]\nworld = 'maze'\n")
    c = load_config(path)
    assert c.run.seed == 5 and c.run.robots == ("a", "b") and c.sim.world == "maze"


ALLOWED = {
    "gridmap": {"gridmap", "numpy", "numba", "scipy", "gtsam", "yaml", "PIL"},
    "transport": {"transport", "zenoh", "msgpack", "zstandard", "numpy", "cryptography", "rosbags"},
    "sim": {"sim", "gridmap", "transport", "pybullet", "numpy", "scipy", "rosbags"},
    "agents": {"agents", "gridmap", "transport", "numpy"},
    "merger": {"merger", "gridmap", "transport", "numpy", "scipy"},
}
STDLIB = {
    "__future__",
    "math",
    "dataclasses",
    "pathlib",
    "json",
    "logging",
    "queue",
    "socket",
    "time",
    "typing",
    "types",
    "re",
    "collections",
    "gzip",
    "os",
    "sys",
    "subprocess",
    "argparse",
    "csv",
    "statistics",
    "tomllib",
    "importlib",
    "signal",
    "shutil",
    "abc",
    "hashlib",
    "itertools",
    "concurrent",
    "random",
    "functools",
    "reprlib",
    "datetime",
    "ipaddress",
    "secrets",
}


def _package(module: str) -> str:
    """The top-level name a module path imports: fleetmap's own subpackages by their folder."""
    parts = module.split(".")
    return parts[1] if parts[0] == "fleetmap" and len(parts) > 1 else parts[0]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {_package(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(_package(node.module))
    return names - STDLIB


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_packages_import_only_what_the_design_table_allows(package):
    files = list((ROOT / package).rglob("*.py"))
    assert files
    for f in files:
        extra = _imports(f) - ALLOWED[package]
        assert not extra, f"{f.relative_to(ROOT)} imports {sorted(extra)}"


def test_only_sim_imports_pybullet_and_only_transport_imports_zenoh():
    for f in ROOT.glob("*/**/*.py"):
        if {"tests", ".venv", "venv", "build"} & set(f.relative_to(ROOT).parts):
            continue  # pip install . leaves copies of the packages in build/
        names = _imports(f)
        if "pybullet" in names:
            assert f.relative_to(ROOT).parts[0] == "sim", f
        if "zenoh" in names:
            assert f.relative_to(ROOT).parts[0] == "transport", f


def test_config_sets_tells_a_key_the_file_sets_from_a_default(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[agent]\nscan_matching = false\n")
    assert config_sets(path, "agent", "scan_matching")  # set, though to the default
    assert not config_sets(path, "agent", "loop_closure")
    assert not config_sets(path, "sim", "scan_matching")
    assert not config_sets(None, "agent", "scan_matching")


def _trajectory_files(tmp_path, est_xyyaw, true_xyyaw):
    """The agent's estimate file (tick, x, y, yaw) and the sim's true poses, start at 0."""
    est = np.column_stack([np.arange(len(est_xyyaw)), est_xyyaw])
    np.save(tmp_path / "est.npy", est)
    return tmp_path / "est.npy", np.asarray(true_xyyaw, float)


def test_trajectory_errors_separate_absolute_from_relative_error(tmp_path):
    from fleetmap.experiments.outputs import trajectory_errors

    n = 301  # a straight 30 m path along x, 0.1 m a pose
    true = np.column_stack([np.arange(n) * 0.1, np.zeros(n), np.zeros(n)])
    # Shifted and turned as a whole: every motion right, the absolute error the shift's.
    yaw = 0.01
    c, s = np.cos(yaw), np.sin(yaw)
    rigid = np.column_stack([c * true[:, 0] + 0.2, s * true[:, 0], np.full(n, yaw)])
    path, truth = _trajectory_files(tmp_path, rigid, true)
    e = trajectory_errors(path, truth, [0.0, 0.0, 0.0])
    assert e["rpe_1m"]["translation_m"] < 1e-9 and e["rpe_10m"]["rotation_deg"] < 1e-9
    assert e["ate_rmse_m"] > 0.2 and e["ate_aligned_rmse_m"] < 1e-9
    # 10 % too long: 0.1 m wrong per metre, 1 m per 10 m.
    scaled = true * np.array([1.1, 1.0, 1.0])
    path, truth = _trajectory_files(tmp_path, scaled, true)
    e = trajectory_errors(path, truth, [0.0, 0.0, 0.0])
    assert e["rpe_1m"]["translation_m"] == pytest.approx(0.1, rel=1e-6)
    assert e["rpe_10m"]["translation_m"] == pytest.approx(1.0, rel=1e-6)
    assert e["rpe_10m"]["pairs"] == n - 100
    # No rigid motion undoes a stretch: aligned, 0.1 m off per metre from the middle.
    assert e["ate_aligned_rmse_m"] == pytest.approx(0.1 * np.std(true[:, 0]), rel=1e-6)
