"""CARMEN log reading on the real logs."""

import numpy as np
import pytest

from fleetmap.sim.carmen import flaser_angles, read_carmen


def test_intel_log_reads_with_corrected_poses_and_raw_odometry(data_dir):
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    assert len(log.scans) == 910
    assert all(s.ranges_m.size == 180 for s in log.scans)
    assert max(float(s.ranges_m.max()) for s in log.scans) == pytest.approx(81.83)
    # the ODOM line repeating each FLASER's corrected pose is dropped: 14541 - 910 remain
    assert len(log.odometry) == 14541 - 910
    assert flaser_angles(180)[0] == pytest.approx(-np.pi / 2)


def test_malformed_logs_name_file_and_line(tmp_path):
    path = tmp_path / "bad.log"
    path.write_text("ODOM 0 0 0 0 0 0 0 host 0\nFLASER 3 1.0 2.0 x 0 0 0 0 0 0 0 h 0\n")
    with pytest.raises(ValueError, match=r"bad.log:2"):
        read_carmen(path)
    (tmp_path / "empty.log").write_text("# nothing\n")
    with pytest.raises(ValueError, match="no FLASER"):
        read_carmen(tmp_path / "empty.log")
