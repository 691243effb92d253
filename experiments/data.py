"""The real data the tests and studies use: what exists, where it comes from, and fetching it.

A data root holds the datasets in one layout (`laser/<log>/<log>-corrected.log.gz`,
`floorplans/...`). The first root that exists is used: FLEETMAP_DATA if it is set, else
`../shared/data` (from the working directory, then beside the checkout), else the user's cache,
where `fleetmap data fetch` puts what it downloads. Every downloaded file is checked against the
SHA-256 in `datasets.json`; map YAML sidecars (scale and origin written down from the upstream
launch and world files) are written from the manifest, not downloaded.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

_BESIDE_CHECKOUT = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
DATA_PREFIX = "data:"


@dataclass(frozen=True)
class DataFile:
    path: str  # inside a data root, "/"-separated
    url: str | None  # upstream; None for a sidecar written from `text`
    sha256: str | None
    text: str | None = None


@dataclass(frozen=True)
class Dataset:
    name: str
    about: str
    licence: str
    citation: str
    files: tuple[DataFile, ...]


def _load_manifest() -> dict[str, Dataset]:
    raw = json.loads(resources.files(__package__).joinpath("datasets.json").read_text())
    datasets = {}
    for name, d in raw.items():
        files = [
            DataFile(f["path"], f.get("url"), f.get("sha256"), f.get("text")) for f in d["files"]
        ]
        if "sidecar_yaml" in d:  # one YAML per image, the same but for the image's name
            files += [
                DataFile(
                    str(Path(f.path).with_suffix(".yaml")),
                    None,
                    None,
                    d["sidecar_yaml"].replace("{image}", Path(f.path).name),
                )
                for f in list(files)
                if f.url
            ]
        datasets[name] = Dataset(name, d["about"], d["licence"], d["citation"], tuple(files))
    return datasets


DATASETS = _load_manifest()


def cache_dir() -> Path:
    """Where `fleetmap data fetch` puts data: the user's cache folder (XDG on Linux)."""
    import pooch

    return Path(pooch.os_cache("fleetmap"))


def data_roots() -> list[Path]:
    """The folders looked at for data, first one that exists wins."""
    if "FLEETMAP_DATA" in os.environ:
        return [Path(os.environ["FLEETMAP_DATA"])]
    return [Path("../shared/data").resolve(), _BESIDE_CHECKOUT, cache_dir()]


def data_dir() -> Path:
    """The data root; ValueError naming where it looked when there is none."""
    candidates = data_roots()
    for path in candidates:
        if path.is_dir():
            return path
    raise ValueError(
        f"no data folder at {', '.join(map(str, candidates))}: run `fleetmap data "
        "fetch` or set FLEETMAP_DATA to a copy of the data"
    )


def dataset_of(path: str) -> Dataset | None:
    """The dataset a data-root path belongs to."""
    for d in DATASETS.values():
        if any(f.path == path for f in d.files):
            return d
    return None


def data_file(path: str) -> Path:
    """One file of the data root; ValueError saying which `fleetmap data fetch` brings it."""
    root = data_dir()
    found = root / path
    if found.is_file():
        return found
    d = dataset_of(path)
    how = (
        (
            f"`fleetmap data fetch {d.name}"
            + ("" if root == cache_dir() else f" --dir {root}")
            + "` brings it"
        )
        if d
        else "no dataset of `fleetmap data list` has it"
    )
    raise ValueError(f"{path} is missing from {root}: {how}")


def carmen_log(name_or_path: str) -> Path:
    """A CARMEN log by path, or by its name in the carmen dataset (`intel`, `aces`, ...)."""
    path = Path(name_or_path)
    if path.exists() or not name_or_path.replace("-", "").isalnum():
        return path
    names = sorted(Path(f.path).parts[1] for f in DATASETS["carmen"].files)
    if name_or_path not in names:
        raise ValueError(
            f"{name_or_path}: no such file, nor a log of the carmen dataset ({', '.join(names)})"
        )
    return data_file(f"laser/{name_or_path}/{name_or_path}-corrected.log.gz")


def resolve_world(spec: str) -> str:
    """A world spec with "data:" (a path inside the data root) made absolute, so scenarios name
    real floor plans the same way on every machine."""
    if spec.startswith(DATA_PREFIX):
        return str(data_dir() / spec[len(DATA_PREFIX) :])
    return spec


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def present(dataset: Dataset, root: Path) -> int:
    """How many of a dataset's files a root holds (downloaded files with the right hash)."""
    return sum(1 for f in dataset.files if _is_present(f, root))


def _is_present(f: DataFile, root: Path) -> bool:
    path = root / f.path
    if not path.is_file():
        return False
    return f.sha256 is None or _sha256(path) == f.sha256


def fetch(names: list[str], dest: Path, mirror: str | None = None) -> dict[str, int]:
    """Download the named datasets (all when empty) into dest, each file checked against its
    SHA-256; from `mirror` (a URL of a data root laid out as dest is) instead of upstream when
    given. Files already there with the right hash are kept. Returns files downloaded per
    dataset; ValueError naming the file when a download fails or its hash is wrong."""
    import pooch

    unknown = sorted(set(names) - set(DATASETS))
    if unknown:
        raise ValueError(f"unknown dataset {', '.join(unknown)}: one of {', '.join(DATASETS)}")
    downloaded = {}
    for name in names or list(DATASETS):
        downloaded[name] = 0
        for f in DATASETS[name].files:
            target = dest / f.path
            if _is_present(f, dest):
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            if f.text is not None:
                target.write_text(f.text)
                continue
            url = f"{mirror.rstrip('/')}/{f.path}" if mirror else f.url
            try:
                pooch.retrieve(
                    url,
                    known_hash=f"sha256:{f.sha256}",
                    fname=target.name,
                    path=target.parent,
                    progressbar=False,
                )
            except ValueError as e:  # pooch: the hash does not match; the file is removed
                raise ValueError(
                    f"{f.path}: downloaded from {url}, SHA-256 does not match "
                    f"the manifest's {f.sha256[:12]}...: {_first_line(e)}"
                ) from None
            except Exception as e:  # requests' errors: unreachable, 404, ...
                raise ValueError(
                    f"{f.path}: download from {url} failed: {_first_line(e)}"
                ) from None
            downloaded[name] += 1
    return downloaded


def _first_line(e: Exception) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0][:200]
