"""Paths and constants the tests share: the repository, its experiment configs, KITTI's real
calibration and metric fixture; a free TCP port for a local rendezvous."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


# Real KITTI ground truth 09/10 and example estimates, carried in the repo (source and licence:
# tests/fixtures/kitti_odom_metric/SOURCE.txt).
KITTI_METRIC_FIXTURE = REPO / "tests" / "fixtures" / "kitti_odom_metric"


# velodyne->cam0 "Tr" of KITTI odometry sequences 04-10 (data_odometry_calib.zip)
KITTI_TR_04_10 = np.array(
    [
        [-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03],
        [-6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02],
        [9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
