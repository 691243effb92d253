"""Inputs at and past the edges of what fleetmap reads: each bad configuration, map or log gives
one ValueError naming the file and the field; maps that are merely unusual are read right."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from fleetmap.experiments.config import config_from_dict, load_config
from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.mapio import read_ros_map
from fleetmap.sim.carmen import read_carmen


@pytest.mark.parametrize(
    "tables, message",
    [
        ({"sim": {"resolution_m": 0}}, "sim.resolution_m is out of range"),
        ({"sim": {"tick_s": 1e-300}}, "sim.tick_s is out of range"),
        ({"sim": {"tick_s": 0.001, "max_sim_time_s": 1e9}}, "more than 10,000,000"),
        ({"sim": {"world_size_m": [30.0, -1.0]}}, "sim.world_size_m is out of range"),
        ({"run": {"robots": ["r0", "r0"]}}, "r0 named more than once"),
        ({"run": {"robots": ["r/0"]}}, "robot id must be 1-64 of"),
        ({"run": {"robots": []}}, "at least one robot"),
        ({"run": {"robots": ["merger"]}}, "node ids, not robots"),
        ({"run": {"run_id": "../x"}}, "run.run_id must be"),
    ],
)
def test_a_bad_configuration_names_its_file_and_field(tmp_path, tables, message):
    with pytest.raises(ValueError, match=message):
        config_from_dict(tables)
    path = tmp_path / "bad.toml"
    lines = []
    for table, fields in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {v!r}".replace("'", '"') for k, v in fields.items()]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as e:
        load_config(path)
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value)
    assert "\n" not in str(e.value)


def _map(tmp_path, image: str, resolution: str = "0.05", extra: str = ""):
    yaml_path = tmp_path / "map.yaml"
    yaml_path.write_text(f"image: {image}\nresolution: {resolution}\norigin: [0, 0, 0]\n{extra}")
    return yaml_path


def test_a_resolution_of_true_is_refused_not_read_as_one_metre(tmp_path):
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "m.pgm")
    with pytest.raises(ValueError, match="map.yaml: resolution must be a positive number"):
        read_ros_map(_map(tmp_path, "m.pgm", "true"))
    with pytest.raises(ValueError, match="map.yaml: free_thresh must be a number"):
        read_ros_map(_map(tmp_path, "m.pgm", extra="free_thresh: low\n"))


def test_a_16_bit_pgm_is_scaled_not_clipped_to_free(tmp_path):
    # maxval 1000: walls at 0, free at 1000, unknown in between (Pillow scales to 0..65535)
    grey = np.array([[0, 1000, 500], [1000, 0, 1000]], dtype=">u2")
    (tmp_path / "m.pgm").write_bytes(b"P5\n3 2\n1000\n" + grey.tobytes())
    classes = read_ros_map(_map(tmp_path, "m.pgm")).classes
    expected = np.array([[OCCUPIED, FREE, UNKNOWN], [FREE, OCCUPIED, FREE]])
    assert np.array_equal(classes, np.flipud(expected))  # row 0 at the lowest y


def test_a_map_larger_than_the_bound_is_refused_by_size(tmp_path, monkeypatch):
    import fleetmap.gridmap.mapio as mapio

    Image.fromarray(np.full((30, 40), 254, np.uint8)).save(tmp_path / "m.png")
    monkeypatch.setattr(mapio, "MAX_MAP_PIXELS", 1000)
    with pytest.raises(ValueError, match=r"map.yaml: image .* has 40 x 30 pixels, more than"):
        read_ros_map(_map(tmp_path, "m.png"))


@pytest.mark.slow
def test_a_plan_larger_than_pillows_own_guard_loads(tmp_path):
    """13,500 x 13,500 pixels: more than Pillow's decompression-bomb limit (about 179 M)."""
    side = 13_500
    plan = np.full((side, side), 254, np.uint8)
    plan[:, side // 2] = 0  # one wall down the middle
    Image.fromarray(plan).save(tmp_path / "big.png", compress_level=1)
    del plan
    classes = read_ros_map(_map(tmp_path, "big.png")).classes
    assert classes.shape == (side, side)
    assert int(np.count_nonzero(classes == OCCUPIED)) == side


@pytest.mark.parametrize(
    "text, message",
    [
        ("ODOM 1.0\n", r"log:1: ODOM needs x y theta, got 1 fields"),
        ("FLASER\n", r"log:1: FLASER without a beam count"),
        ("FLASER 3 1 2\n", r"log:1: FLASER with 3 beams has 4 fields"),
        ("FLASER 1 nan 0 0 0 0 0 0 0\n", r"log:1: FLASER ranges is not finite"),
    ],
)
def test_a_malformed_log_line_names_the_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.log"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_carmen(path)


def test_start_poses_on_a_wall_or_on_each_other_fail_before_any_node_starts(tmp_path):
    from fleetmap.experiments.api import run

    with pytest.raises(ValueError, match=r"run.starts: start 0 at \(3.00, 3.00\) overlaps"):
        run(
            None,
            run={
                "robots": ["r0", "r1"],
                "starts": [[3.0, 3.0, 0.0], [3.0, 3.0, 0.0]],
                "out_dir": str(tmp_path),
            },
            sim={"world": "maze"},
        )
