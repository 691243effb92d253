"""fleetmap: multi-robot collaborative mapping and exploration over Zenoh.

The subpackages live in the repository's top-level folders and install under this name:
`fleetmap.gridmap` (grids, matching, alignment), `fleetmap.sim` (PyBullet world and clock),
`fleetmap.agents` (one robot: local SLAM, publishing, driving), `fleetmap.merger` (map fusion,
frontiers, assignment), `fleetmap.transport` (keys, wire format, sessions) and
`fleetmap.experiments` (CLI, runs, sweeps, studies).
"""

from importlib import metadata as _metadata
from pathlib import Path as _Path

try:
    __version__ = _metadata.version("fleetmap")
except _metadata.PackageNotFoundError:
    __version__ = "unknown"

# In a source checkout on PYTHONPATH (no install) the subpackages are this folder's siblings;
# an installed wheel has them inside it, and then nothing is added.
_checkout = _Path(__file__).resolve().parent.parent
if not (_Path(__file__).parent / "agents").is_dir() and (_checkout / "agents").is_dir():
    __path__.append(str(_checkout))
