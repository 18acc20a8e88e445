"""Ray-cast pinhole cameras with procedural textures: KITTI's image_2 and multi-camera rigs.

A :class:`Camera` is built from intrinsics ``K``, a LiDAR -> camera extrinsic and an image size
(:meth:`Camera.from_kitti` for image_2, :meth:`Camera.from_rig` for a
:class:`~dvlo4d.data.synth.presets.RigCameraSpec`).

The KITTI calibration follows KITTI odometry: ``P0..P3`` rectified projections (cam0 at the
origin, image_2 a colour camera ~6 cm to the left of it), ``Tr`` the velodyne -> cam0 extrinsic of
a LiDAR mounted ~0.27 m behind and above the cameras. Smaller images scale the intrinsics, so the
field of view stays KITTI's.
"""

from __future__ import annotations

import numpy as np

from dvlo4d.data.kitti import KittiCalib

from . import textures
from .presets import CameraSpec, RigCameraSpec
from .raycast import Hits, rotate
from .world import World

KITTI_SIZE = (1241, 376)  # (width, height)
_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
# camera centre offsets b of P_i = K [I | b] (metres, cam0 coordinates)
_BASELINES = {
    "P0": (0.0, 0.0, 0.0),
    "P1": (-0.5372, 0.0, 0.0),
    "P2": (0.0631, -0.0002, 0.0038),
    "P3": (-0.4692, 0.0033, 0.0049),
}
_TR_ANGLES = (0.0072, -0.0081, 0.0004)  # small rotation [rad] of the LiDAR mount (x, y, z)
_TR_T = (-0.012, -0.054, -0.292)  # LiDAR origin in cam0 coordinates [m]


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / theta
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k


def kitti_like_calib(spec: CameraSpec) -> KittiCalib:
    """KITTI-like calibration for an image of ``spec``'s size (intrinsics scaled from 1241 x 376,
    pixel centres kept aligned)."""
    sx, sy = spec.width / KITTI_SIZE[0], spec.height / KITTI_SIZE[1]
    K = _K.copy()
    K[0, 0], K[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    K[0, 2], K[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    P = {k: K @ np.column_stack([np.eye(3), b]) for k, b in _BASELINES.items()}
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # LiDAR xyz -> camera xyz
    Tr = np.eye(4)
    Tr[:3, :3] = _rodrigues(np.array(_TR_ANGLES)) @ axes
    Tr[:3, 3] = _TR_T
    return KittiCalib(P["P0"], P["P1"], P["P2"], P["P3"], Tr)


class Camera:
    """Pinhole camera of intrinsics ``K`` (3, 3) and extrinsic ``camera_SE3_lidar`` (4, 4, LiDAR
    -> camera; camera frame x right, y down, z forward), ``width`` x ``height`` px: one ray per
    pixel centre (integer pixel coordinates, the convention of ``K @ camera_SE3_lidar[:3]``
    projections). Depths are along the optical axis (camera z), as the projection's."""

    def __init__(self, K: np.ndarray, camera_SE3_lidar: np.ndarray, width: int, height: int, name: str = "image_2"):
        self.name = name
        self.width, self.height = int(width), int(height)
        self.K = np.asarray(K, np.float64)
        self.camera_SE3_lidar = np.asarray(camera_SE3_lidar, np.float64)
        R, t = self.camera_SE3_lidar[:3, :3], self.camera_SE3_lidar[:3, 3]
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)  # (H*W, 3)
        d_cam = np.linalg.solve(self.K, pix.T).T  # (H*W, 3), z = 1: ray parameter = depth
        self.origin = -R.T @ t  # (3,) camera centre in the LiDAR frame
        self.directions = (d_cam @ R).astype(np.float32)  # (H*W, 3) = (R^T d)^T, LiDAR frame
        self.ray_length = np.linalg.norm(self.directions, axis=1)  # (H*W,) metres per unit of depth

    @classmethod
    def from_kitti(cls, spec: CameraSpec, calib: KittiCalib) -> Camera:
        """image_2 of a KITTI calibration: ``K`` of ``P2``, extrinsic cam2 <- velodyne
        (``Tr`` followed by image_2's offset from cam0)."""
        K = calib.P2[:, :3]
        b = np.linalg.solve(K, calib.P2[:, 3])  # cam2 = cam0 + b
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = calib.Tr[:3, :3], b + calib.Tr[:3, 3]
        return cls(K, T, spec.width, spec.height, "image_2")

    @classmethod
    def from_rig(cls, spec: RigCameraSpec) -> Camera:
        """One camera of a multi-camera rig."""
        return cls(spec.K, spec.camera_SE3_lidar, spec.width, spec.height, spec.name)

    @property
    def lidar_to_image(self) -> np.ndarray:
        """(3, 4) projection of LiDAR-frame points into this image: ``K @ camera_SE3_lidar[:3]``."""
        return self.K @ self.camera_SE3_lidar[:3]

    def rays(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World origin (3,) and float32 directions (H*W, 3) for a sensor pose (4, 4)."""
        R, t = pose[:3, :3], pose[:3, 3]
        return R @ self.origin + t, rotate(self.directions, R)

    def image(
        self, hits: Hits, origin: np.ndarray, dirs: np.ndarray, world: World, seed: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and depth float32 (H, W) (0 where nothing was hit) from the hits
        of the rays ``origin`` (3,), ``dirs`` (H*W, 3) of :meth:`rays`."""
        rgb = np.empty((len(dirs), 3), np.float32)
        hit = hits.hit
        idx = np.flatnonzero(hit)
        t = hits.t[idx]
        points = origin.astype(np.float32) + dirs[idx] * t[:, None]
        distance = t * self.ray_length[idx]
        rgb[idx] = textures.shade(
            points, hits.normal[idx], hits.material[idx], hits.colour[idx], distance, world.ground, world.sun, seed
        )
        miss = np.flatnonzero(~hit)
        rgb[miss] = textures.sky(dirs[miss], seed)
        image = (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).reshape(self.height, self.width, 3)
        depth = np.where(hit, hits.t, 0.0).astype(np.float32).reshape(self.height, self.width)
        return image, depth
