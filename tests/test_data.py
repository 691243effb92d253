"""fleetmap data: the manifest against the shared copy, and the download path through a real
HTTP server on 127.0.0.1 serving a data root."""

import functools
import http.server
import shutil
import threading

import pytest

from fleetmap.experiments import data
from fleetmap.experiments.cli import main
from fleetmap.sim.worlds import load_world


@pytest.fixture
def served(tmp_path):
    """A copy of the stage dataset's images in a folder served over HTTP; yields (root, url,
    paths requested)."""
    src = data.data_dir()
    root = tmp_path / "served"
    for f in data.DATASETS["stage"].files:
        if f.url:
            (root / f.path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(src / f.path, root / f.path)
    requested = []

    class Handler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            requested.append(self.path)

    server = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(Handler, directory=str(root))
    )
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield root, f"http://127.0.0.1:{server.server_address[1]}", requested
    finally:
        server.shutdown()
        server.server_close()


def test_the_manifest_hashes_match_the_shared_copy(data_dir):
    for d in data.DATASETS.values():
        assert data.present(d, data_dir) == len(d.files), d.name


def test_fetch_downloads_checks_hashes_and_writes_sidecars(served, tmp_path, data_dir):
    root, url, requested = served
    dest = tmp_path / "cache"
    assert data.fetch(["stage"], dest, mirror=url) == {"stage": 5}
    assert len(requested) == 5
    assert data.present(data.DATASETS["stage"], dest) == 10  # 5 images, 5 YAML sidecars
    fetched = load_world(str(dest / "floorplans/stage_bitmaps/autolab.yaml")).truth
    shared = load_world(str(data_dir / "floorplans/stage_bitmaps/autolab.yaml")).truth
    assert fetched.occupied.shape == shared.occupied.shape
    assert (fetched.occupied == shared.occupied).all() and fetched.occupied.any()
    assert data.fetch(["stage"], dest, mirror=url) == {"stage": 0}  # all there: nothing asked
    assert len(requested) == 5


def test_a_file_with_the_wrong_hash_is_refused_and_not_kept(served, tmp_path):
    root, url, _ = served
    image = root / "floorplans/stage_bitmaps/cave.png"
    image.write_bytes(image.read_bytes()[:-1] + b"x")
    dest = tmp_path / "cache"
    with pytest.raises(
        ValueError,
        match=r"floorplans/stage_bitmaps/cave.png: downloaded from "
        r"http://127.0.0.1:\d+/.*SHA-256 does not match",
    ):
        data.fetch(["stage"], dest, mirror=url)
    assert not (dest / "floorplans/stage_bitmaps/cave.png").exists()


def test_an_unreachable_mirror_and_an_unknown_dataset_are_named(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset nope: one of carmen"):
        data.fetch(["nope"], tmp_path)
    with pytest.raises(ValueError, match=r"laser/\w+/.*download from http://127.0.0.1:9/"):
        data.fetch(["carmen"], tmp_path, mirror="http://127.0.0.1:9")


def test_a_missing_file_says_which_fetch_brings_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("FLEETMAP_DATA", str(tmp_path))
    with pytest.raises(
        ValueError,
        match=rf"laser/intel/intel-corrected.log.gz is missing from "
        rf"{tmp_path}: `fleetmap data fetch carmen --dir ",
    ):
        data.carmen_log("intel")
    assert main(["data", "list"]) == 0
    out = capsys.readouterr().out
    assert f"carmen  0/13 files, missing: fleetmap data fetch carmen --dir {tmp_path}" in out
    monkeypatch.setenv("FLEETMAP_DATA", str(tmp_path / "absent"))
    assert main(["data", "list"]) == 0
    assert "no data folder at" in capsys.readouterr().out


def test_a_log_by_name_comes_from_the_data_root(data_dir, monkeypatch):
    monkeypatch.setenv("FLEETMAP_DATA", str(data_dir))
    assert data.carmen_log("aces") == data_dir / "laser/aces/aces-corrected.log.gz"
    with pytest.raises(ValueError, match="nosuchlog: no such file, nor a log of the carmen"):
        data.carmen_log("nosuchlog")
