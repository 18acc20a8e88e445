"""Shared fixtures: paths to the real KITTI ground truth and a KITTI extrinsic."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
KITTI_METRIC_FIXTURE = SHARED / "fixtures" / "kitti_odom_metric"

# velodyne->cam0 "Tr" of KITTI odometry sequences 04-10 (data_odometry_calib.zip)
KITTI_TR_04_10 = np.array(
    [
        [-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03],
        [-6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02],
        [9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


@pytest.fixture(scope="session")
def kitti_fixture() -> Path:
    if not KITTI_METRIC_FIXTURE.is_dir():
        pytest.fail(f"KITTI metric fixture missing at {KITTI_METRIC_FIXTURE} (../shared beside the repo)")
    return KITTI_METRIC_FIXTURE
