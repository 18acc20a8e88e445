"""A KITTI-layout folder written from a known static scene and trajectory (the truth returned), and
its shards."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvlo4d.data import kitti as K
from dvlo4d.data import shards as S
from dvlo4d.geometry import se3_inverse
from tests.helpers.paths import KITTI_TR_04_10

IMAGE_HW = (20, 60)


def make_calib() -> K.KittiCalib:
    P = np.array([[60.0, 0, 30.0, 0], [0, 60.0, 10.0, 0], [0, 0, 1, 0]])
    P2 = P.copy()
    P2[:, 3] = [4.5, -0.1, 0.004]
    return K.KittiCalib(P, P, P2, P2, KITTI_TR_04_10.copy())


def world_points(rng: np.random.Generator, n: int = 1500) -> np.ndarray:
    """A static scene (n, 3): a ground plane and walls around the origin, in the LiDAR FOV."""
    ground = np.c_[rng.uniform(-18, 18, (n // 3, 2)), np.full(n // 3, -1.7)]
    ang = rng.uniform(-np.pi, np.pi, n - n // 3)
    r = rng.choice([8.0, 14.0], n - n // 3) + rng.normal(0, 0.05, n - n // 3)
    walls = np.c_[r * np.cos(ang), r * np.sin(ang), rng.uniform(-1.6, 0.3, n - n // 3)]
    return np.vstack([ground, walls])


def lidar_trajectory(n: int, rng: np.random.Generator) -> np.ndarray:
    """LiDAR poses P_t (n, 4, 4): forward motion with a little yaw and jitter."""
    P = np.tile(np.eye(4), (n, 1, 1))
    for t in range(1, n):
        yaw = 0.02 + rng.normal(0, 0.005)
        step = np.eye(4)
        step[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        step[:3, 3] = [0.6 + rng.normal(0, 0.05), rng.normal(0, 0.02), rng.normal(0, 0.01)]
        P[t] = P[t - 1] @ step
    return P


def make_kitti(root: Path, lengths: dict[str, int], seed: int = 0, labeled: bool = True) -> dict:
    """A tiny KITTI-layout root; returns per sequence the LiDAR poses, scans and images written."""
    rng = np.random.default_rng(seed)
    calib, Tr = make_calib(), KITTI_TR_04_10
    truth = {}
    for seq, n in lengths.items():
        W = world_points(rng)
        P = lidar_trajectory(n, rng)
        scans, images = [], []
        with K.KittiSequenceWriter(root, seq, calib, labeled=labeled) as w:
            for t in range(n):
                inv = se3_inverse(P[t])
                xyz = W @ inv[:3, :3].T + inv[:3, 3]
                scan = np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)
                image = rng.integers(0, 256, (*IMAGE_HW, 3), dtype=np.uint8)
                w.add_frame(scan, image, Tr @ P[t] @ se3_inverse(Tr), 0.1 * t)
                scans.append(scan)
                images.append(image)
        truth[seq] = {"P": P, "scans": scans, "images": images}
    return truth


def write(root: Path, out: Path, seqs: list[str], clip_len: int = 4, **kw) -> dict:
    cfg = S.WriteConfig(str(root), seqs, str(out), clip_len, **kw)
    return S.write_shards(cfg, progress=False, log=lambda m: None)
