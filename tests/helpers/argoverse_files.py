"""An Argoverse-1 tracking log written from a known trajectory and ring cameras: LiDAR sweeps
(PLY), city poses, calibration JSON and camera frames at 30 Hz, the truth returned."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dvlo4d.data import argoverse as A

LOG_ID = "0c6e62d7-bdfa-3061-8d3d-03b13aa21f68"


T0 = 315_969_904_019_876_000  # a realistic Argoverse-1 timestamp [ns]


SWEEP_NS = 100_000_000  # 10 Hz LiDAR


FRAME_NS = 33_333_333  # 30 Hz ring cameras


N_SWEEPS = 5


H, W = 48, 64


# (name, yaw of the optical axis in the ego frame [rad], camera position in the ego frame [m])
CAMERAS = (
    ("ring_front_center", 0.0, (1.6, 0.0, 1.4)),
    ("ring_side_left", math.pi / 2, (1.2, 0.8, 1.3)),
    ("ring_rear_right", -3 * math.pi / 4, (0.1, -0.7, 1.5)),
)


K_TEST = np.array([[50.0, 0.25, 31.5], [0.0, 52.0, 23.5], [0.0, 0.0, 1.0]])


def rodrigues(axis, angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` by ``angle`` (Rodrigues' formula)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    S = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * S + (1 - math.cos(angle)) * S @ S


def camera_axes(yaw: float) -> np.ndarray:
    """Columns: camera x (right), y (down), z (optical axis) in ego coordinates, for a level
    camera looking along ``yaw`` (ego x forward, y left, z up)."""
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return np.stack([right, np.array([0.0, 0.0, -1.0]), forward], axis=1)


def camera_calib(name: str, yaw: float, position) -> A.CameraCalib:
    R = camera_axes(yaw)  # camera -> ego rotation
    E = np.eye(4)  # ego -> camera, inverted by hand: [R^T | -R^T c]
    E[:3, :3] = R.T
    E[:3, 3] = -R.T @ np.asarray(position, float)
    return A.CameraCalib(name, K_TEST.copy(), E)


def trajectory() -> tuple[np.ndarray, np.ndarray]:
    """(F, 4, 4) city_SE3_egovehicle on a curve, and the (F, 4) w, x, y, z quaternions of it."""
    poses, quats = [], []
    for k in range(N_SWEEPS):
        axis = np.array([0.1, 0.05 * k, 1.0])
        axis /= np.linalg.norm(axis)
        angle = 0.2 + 0.3 * k
        P = np.eye(4)
        P[:3, :3] = rodrigues(axis, angle)
        P[:3, 3] = [2500.0 + 20 * math.sin(0.3 * k), 1300.0 + 20 * (1 - math.cos(0.3 * k)), 10.0 + 0.1 * k]
        poses.append(P)
        quats.append([math.cos(angle / 2), *(math.sin(angle / 2) * axis)])
    return np.stack(poses), np.array(quats)


def image_times(cam: int) -> np.ndarray:
    """Image timestamps of camera ``cam``: 3 per sweep with up to 5 ms jitter, from one frame
    before the first sweep to one after the last. Image 3k + 1 is the one nearest sweep k."""
    rng = np.random.default_rng(10 + cam)
    j = np.arange(-1, 3 * N_SWEEPS + 1)
    jitter = rng.integers(-5_000_000, 5_000_000, size=j.size)
    return T0 + j * FRAME_NS + jitter


def colour(cam: int, j: int) -> int:
    return (20 + 11 * j + 70 * cam) % 240


def write_log(split_dir: Path, log_id: str = LOG_ID, labeled: bool = True) -> dict:
    rng = np.random.default_rng(0)
    calibs = [camera_calib(*c) for c in CAMERAS]
    poses, quats = trajectory()
    sweep_times = T0 + np.arange(N_SWEEPS, dtype=np.int64) * SWEEP_NS
    scans = []
    with A.ArgoverseLogWriter(split_dir, log_id, calibs) as w:
        for k, t in enumerate(sweep_times):
            pts = np.concatenate([rng.normal(scale=15, size=(300 + k, 3)), rng.uniform(0, 255, (300 + k, 1))], 1)
            scans.append(pts.astype(np.float32))
            w.add_sweep(int(t), scans[-1], poses[k] if labeled else None)
        for c, (name, _, _) in enumerate(CAMERAS):
            for j, t in enumerate(image_times(c)):
                w.add_image(name, int(t), np.full((H, W, 3), colour(c, j), np.uint8))
    return {
        "folder": split_dir / log_id,
        "scans": scans,
        "poses": poses,
        "quats": quats,
        "sweep_times": sweep_times,
        "calibs": calibs,
    }
