"""Camera-0 trajectories to score: the model's LiDAR-frame relative poses turned into a KITTI
camera-0 trajectory, and the zero-motion and mean-velocity reference trajectories.

Camera 0 is the frame of KITTI's pose files and the one the devkit scores in
(:mod:`dvlo4d.evaluation.report` scores and writes what is built here). The model predicts
LiDAR-frame relative poses; :func:`lidar_relative_to_cam_trajectory` turns them into a camera-0
trajectory (``C_t = Tr @ P_t @ inv(Tr)`` with ``P_t`` the chained LiDAR poses).
:func:`reference_baselines` gives the two rows that need only the ground truth, named
:data:`ZERO_MOTION` and :data:`MEAN_VELOCITY`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dvlo4d.data.kitti import write_poses
from dvlo4d.geometry import accumulate_poses, lidar_to_cam, relative_poses
from dvlo4d.metrics import ArrayLike, as_poses

__all__ = [
    "ZERO_MOTION",
    "MEAN_VELOCITY",
    "lidar_relative_to_cam_trajectory",
    "write_lidar_relative_poses",
    "zero_motion_trajectory",
    "mean_relative_translation",
    "mean_velocity_trajectory",
    "reference_baselines",
]

ZERO_MOTION = "Zero motion"
MEAN_VELOCITY = "Mean velocity"


def lidar_relative_to_cam_trajectory(rel_lidar: ArrayLike, Tr: ArrayLike, start: ArrayLike | None = None) -> np.ndarray:
    """Camera-0 trajectory (N+1, 4, 4) from N LiDAR-frame relative poses ``inv(P_{t-1}) P_t``.

    ``C_t = Tr @ P_t @ inv(Tr)`` with ``P_t`` the chained relative poses; ``start`` (4, 4) is
    the camera-0 pose of frame 0 (identity, as in KITTI's files, by default). ``Tr``: the
    velodyne->cam0 matrix, (3, 4) or (4, 4).
    """
    rel = as_poses(rel_lidar, "rel_lidar")
    cam = lidar_to_cam(accumulate_poses(rel), np.asarray(Tr, dtype=np.float64))  # (N+1, 4, 4), cam[0] = I
    if start is not None:
        cam = as_poses(np.asarray(start, dtype=np.float64)[None], "start")[0] @ cam
    return cam


def write_lidar_relative_poses(
    path: str | os.PathLike, rel_lidar: ArrayLike, Tr: ArrayLike, start: ArrayLike | None = None
) -> np.ndarray:
    """Write :func:`lidar_relative_to_cam_trajectory` as a KITTI poses file; returns it."""
    cam = lidar_relative_to_cam_trajectory(rel_lidar, Tr, start)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_poses(path, cam)
    return cam


def zero_motion_trajectory(num_frames: int, start: ArrayLike | None = None) -> np.ndarray:
    """The zero-motion baseline (num_frames, 4, 4): every relative pose is the identity, so
    every pose equals ``start`` (identity by default)."""
    P0 = np.eye(4) if start is None else as_poses(np.asarray(start, dtype=np.float64)[None], "start")[0]
    return np.repeat(P0[None], num_frames, axis=0)


def mean_relative_translation(gt: ArrayLike) -> np.ndarray:
    """Mean (3,) of the translations of the relative poses ``inv(gt_{t-1}) gt_t`` (N-1 of
    them), i.e. the average per-frame motion expressed in the previous frame."""
    g = as_poses(gt, "gt")
    if g.shape[0] < 2:
        raise ValueError("mean_relative_translation: needs at least two poses")
    return relative_poses(g)[:, :3, 3].mean(axis=0)


def mean_velocity_trajectory(
    num_frames: int, mean_translation: ArrayLike, start: ArrayLike | None = None
) -> np.ndarray:
    """The mean-velocity baseline (num_frames, 4, 4): every relative pose is
    ``[I | mean_translation]`` (no rotation), i.e. a constant-velocity straight line from
    ``start`` (identity by default) along ``R_start @ mean_translation``."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(mean_translation, dtype=np.float64).reshape(3)
    rel = np.repeat(T[None], max(num_frames - 1, 0), axis=0)
    P0 = zero_motion_trajectory(1, start)[0]
    return P0 @ accumulate_poses(rel)[:num_frames]


def reference_baselines(
    gts: Mapping[str, ArrayLike], mean_translation: ArrayLike | None = None
) -> dict[str, dict[str, np.ndarray]]:
    """``{"Zero motion": {seq: traj}, "Mean velocity": {seq: traj}}`` for camera-0 GT ``{seq: (N, 4, 4)}``.

    Both start at the ground truth's first pose. The mean-velocity step is ``mean_translation``
    (3,) when given (e.g. the mean relative translation of the training sequences, a fair
    baseline); otherwise each sequence's own GT mean (an oracle that knows the average speed).
    """
    zero: dict[str, np.ndarray] = {}
    const: dict[str, np.ndarray] = {}
    for seq, gt in sorted(gts.items()):
        g = as_poses(gt, f"{seq} gt")
        step = mean_relative_translation(g) if mean_translation is None else mean_translation
        zero[seq] = zero_motion_trajectory(g.shape[0], g[0])
        const[seq] = mean_velocity_trajectory(g.shape[0], step, g[0])
    return {ZERO_MOTION: zero, MEAN_VELOCITY: const}
