"""fleetmap: multi-robot collaborative mapping and exploration over Zenoh.

The subpackages live in the repository's top-level folders and install under this name:
`fleetmap.gridmap` (grids, matching, alignment), `fleetmap.sim` (PyBullet world and clock),
`fleetmap.agents` (one robot: local SLAM, publishing, driving), `fleetmap.merger` (map fusion,
frontiers, assignment), `fleetmap.transport` (keys, wire format, sessions) and
`fleetmap.experiments` (CLI, runs, sweeps, studies).
"""

from pathlib import Path as _Path


def __getattr__(name: str) -> str:
    if name == "__version__":  # read on use: importlib.metadata costs a tenth of a second
        from importlib import metadata

        try:
            return metadata.version("fleetmap")
        except metadata.PackageNotFoundError:
            return "unknown"
    raise AttributeError(f"module 'fleetmap' has no attribute {name!r}")


# In a source checkout on PYTHONPATH (no install) the subpackages are this folder's siblings;
# an installed wheel has them inside it, and then nothing is added.
_checkout = _Path(__file__).resolve().parent.parent
if not (_Path(__file__).parent / "agents").is_dir() and (_checkout / "agents").is_dir():
    __path__.append(str(_checkout))
