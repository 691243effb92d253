"""The numbers of a run do not depend on the CPU it runs on.

NumPy picks code paths for exp, log, arctan2 and more by the CPU's instruction sets (AVX-512
paths give other last bits), and OpenBLAS picks its LAPACK kernels by the CPU model. The code
avoids both where a run's numbers come from. Here the other machines are made on this one: a
child process with NumPy's dispatched paths switched off (NPY_DISABLE_CPU_FEATURES) and
OpenBLAS forced to an older core (OPENBLAS_CORETYPE) must give the same bits as one without.
"""

import os
import subprocess
import sys

import pytest

# Scan matching on the Intel log (correlative search on the likelihood field, point-to-line
# refinement): the matched poses' bytes, hashed. Not the loop closure's pose graph: scipy's
# least_squares works through BLAS, so its last bits do depend on the CPU (README: Sweeps).
TRACK_INTEL = """
import hashlib, math
import numpy as np
from fleetmap.agents.scan_matching import ScanMatcher
from fleetmap.experiments.data import data_dir
from fleetmap.gridmap.transform import compose, invert
from fleetmap.sim.carmen import flaser_angles, read_carmen

log = read_carmen(data_dir() / "laser" / "intel" / "intel-corrected.log.gz")
origin = invert(log.scans[0].pose)
matcher, rng, poses, matched = ScanMatcher(), np.random.default_rng(0), [], 0
for s in log.scans[:150]:
    truth = compose(origin, s.pose)
    guess = (truth[0] + rng.uniform(-0.05, 0.05), truth[1] + rng.uniform(-0.05, 0.05),
             truth[2] + math.radians(rng.uniform(-2, 2)))
    r = np.where(s.ranges_m >= 20.0, 20.0, s.ranges_m)
    pose, ok = matcher.match(guess, r, flaser_angles(r.size), 20.0)
    poses.append(pose)
    matched += ok
print(hashlib.sha256(np.array(poses).tobytes()).hexdigest(), matched)
"""


def _run(code: str, extra_env: dict[str, str]) -> str:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE")
    }
    env.update(extra_env)
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.strip()


@pytest.mark.slow
def test_scan_matching_gives_the_same_bits_on_older_cpus(data_dir, older_cpus):
    here = _run(TRACK_INTEL, {})
    digest, matched = here.split()
    assert len(digest) == 64 and int(matched) >= 100  # most poses come from a match
    for env in older_cpus:
        assert _run(TRACK_INTEL, env) == here, env
