"""Online odometry: feed scans and images one at a time, get the accumulated pose.

    odo = Odometry.from_checkpoint("runs/tiny/checkpoints/last.ckpt", device="cuda")
    for scan, image in sensor_stream:            # scan (N, 4) float32, image uint8 RGB
        pose = odo.step(scan, image, calib)      # (4, 4) LiDAR pose in the first frame
    odo.trajectory                               # (T, 4, 4), one pose per step

The memory banks stay between calls (the Temporal Interaction and Update module sees the last
T_h frames), exactly as ``dvlo4d evaluate`` runs a sequence, so both give the same numbers.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from dvlo4d.data.kitti import KittiCalib
from dvlo4d.data.transforms import ClipTransform, prepare_image
from dvlo4d.data.transforms import project_scan
from dvlo4d.lit import DVLO4DModule, predicted_pose


class Odometry:
    """Stateful LiDAR-camera odometry around a trained :class:`DVLO4DModule`."""

    def __init__(self, module: DVLO4DModule, calib: KittiCalib | np.ndarray | None = None):
        self.module = module.eval()
        self.transform = dataclasses.replace(ClipTransform.from_config(module.cfg.data, module.cfg.run.seed),
                                             frame_step=1, lidar_noise_sigma=0.0)
        self.calib = calib
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu",
                        calib: KittiCalib | np.ndarray | None = None) -> "Odometry":
        from dvlo4d.evaluate import load_module

        return cls(load_module(path, device), calib)

    @property
    def device(self) -> torch.device:
        return self.module.device

    def reset(self) -> None:
        """Forget the past: empty memory banks, the next frame becomes the origin."""
        self._memory = self.module.net.init_memory(1, self.device)
        self._previous = None  # encoding of the previous frame
        self._poses: list[np.ndarray] = []

    @property
    def trajectory(self) -> np.ndarray:
        """(T, 4, 4) float64 LiDAR poses of every frame seen, the first one the identity."""
        return np.stack(self._poses) if self._poses else np.zeros((0, 4, 4))

    def _lidar_to_image(self, calib: KittiCalib | np.ndarray | None) -> np.ndarray:
        calib = calib if calib is not None else self.calib
        if calib is None:
            raise ValueError("Odometry.step needs a calib (KittiCalib or a (3, 4) P2 @ Tr) once")
        self.calib = calib
        return calib.lidar_to_image2 if isinstance(calib, KittiCalib) else np.asarray(calib, np.float64)

    def _encode(self, scan: np.ndarray, image: np.ndarray, calib: KittiCalib | np.ndarray | None):
        """The network's encoding of one frame, preprocessed exactly as ``dvlo4d evaluate`` does."""
        t = self.transform
        xyz = t.frame_points(np.asarray(scan, np.float32), np.eye(4), "online", 0, 0)
        grid = project_scan(xyz, t.grid_h, t.grid_w, t.fov_up_deg, t.fov_down_deg)
        img = prepare_image(np.asarray(image), t.image_h, t.image_w)
        l2i = torch.from_numpy(self._lidar_to_image(calib).astype(np.float32))
        d = self.device
        size = torch.tensor([[image.shape[:2]]], dtype=torch.long, device=d)  # (1, 1, 2)
        return self.module.net.encode(grid[None].to(d), img[None, None].to(d), l2i[None, None].to(d), size)

    @torch.no_grad()
    def step(self, scan: np.ndarray, image: np.ndarray, calib: KittiCalib | np.ndarray | None = None) -> np.ndarray:
        """Add a frame (scan (N, 4) or (N, 3) float32 LiDAR points, image uint8 RGB (h, w, 3)) and
        return its accumulated (4, 4) LiDAR pose relative to the first frame."""
        frame = self._encode(scan, image, calib)
        if self._previous is None:
            pose = np.eye(4)
        else:
            out = self.module.net.estimate(self._previous, frame, self._memory)
            self._memory = out.memory
            pose = self._poses[-1] @ predicted_pose(out)[0].double().cpu().numpy()
        self._previous = frame
        self._poses.append(pose)
        return pose
