"""Figures for papers: a map figure with a legend of the classes and robots outside the map, a
scale bar and a caption of the run's facts, as PNG and SVG (text kept as text)."""

import re

import numpy as np
import pytest
from matplotlib.image import imread

from fleetmap.experiments.figures import (
    MapPicture,
    _scale_m,
    caption_of,
    write_map_figure,
    write_runs_figure,
)
from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN


def _picture(caption: str = "") -> MapPicture:
    """A 4 x 2 m room (5 cm cells): walls round free floor, an unknown corner, one path."""
    classes = np.full((40, 80), FREE, np.uint8)
    classes[[0, -1], :] = OCCUPIED
    classes[:, [0, -1]] = OCCUPIED
    classes[25:, 60:] = UNKNOWN
    path = np.array([[0.5, 0.5, 0.0], [1.5, 0.6, 0.1], [2.5, 1.0, 0.3]] * 5)
    return MapPicture(classes, 0.05, 0, 0, {"r0": path}, caption=caption)


def _svg_text(path) -> str:
    return " ".join(re.findall(r">([^<>]+)</text>", path.read_text()))


def test_a_map_figure_has_the_legend_the_scale_and_the_caption(tmp_path):
    files = write_map_figure(tmp_path / "map.png", _picture("office · 1 robot · 12.0 s sim"))
    assert [f.name for f in files] == ["map.png", "map.svg"]
    png = imread(files[0])
    assert png.shape[0] > 300 and png.shape[1] > 600
    text = _svg_text(files[1])
    for label in ("occupied", "free", "unknown", "r0", "0.5 m", "office · 1 robot · 12.0 s sim"):
        assert label in text, (label, text)


def test_runs_side_by_side_share_one_legend(tmp_path):
    files = write_runs_figure(
        tmp_path / "f.png", [_picture("a run"), _picture("b run")], ["A", "B"]
    )
    text = _svg_text(files[1])
    assert "A" in text and "B" in text and "a run" in text and "b run" in text
    assert text.count("occupied") == 1  # one legend for both
    with pytest.raises(ValueError, match="no runs"):
        write_runs_figure(tmp_path / "g.png", [], [])


def test_the_caption_holds_the_runs_facts():
    metrics = {
        "world": "office",
        "robots": ["r0", "r1", "r2"],
        "strategy": "greedy",
        "sim_time_s": 164.1,
        "end_reason": "explored",
        "map_quality": {"coverage": 0.9721},
    }
    assert (
        caption_of(metrics)
        == "office · 3 robots · greedy · 164.1 s sim (explored) · coverage 0.972"
    )


@pytest.mark.parametrize("width, bar", [(30.0, 5.0), (14.0, 2.0), (4.0, 0.5), (120.0, 20.0)])
def test_the_scale_bar_is_a_round_length_near_a_fifth_of_the_width(width, bar):
    assert _scale_m(width) == bar
