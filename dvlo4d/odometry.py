"""Online odometry: feed scans and images one at a time, get the accumulated pose.

    odo = Odometry.from_checkpoint("runs/tiny/checkpoints/last.ckpt", device="cuda")
    for scan, image in sensor_stream:            # scan (N, 4) float32, image uint8 RGB
        pose = odo.step(scan, image, calib)      # (4, 4) LiDAR pose in the first frame
                                                 # (N_c cameras: a list of images, (N_c, 3, 4) calib)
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
from dvlo4d.data.shards import RawClip
from dvlo4d.data.transforms import ClipTransform
from dvlo4d.training.lit import DVLO4DModule, predicted_pose

Calib = KittiCalib | np.ndarray  # KittiCalib, or (3, 4) / (N_c, 3, 4) LiDAR -> image projections


class Odometry:
    """Stateful LiDAR-camera odometry around a trained :class:`DVLO4DModule`."""

    def __init__(self, module: DVLO4DModule, calib: Calib | None = None):
        self.module = module.eval()
        self.transform = dataclasses.replace(ClipTransform.from_config(module.cfg.data, module.cfg.run.seed),
                                             frame_step=1, lidar_noise_sigma=0.0)
        self.calib = calib
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu",
                        calib: Calib | None = None) -> "Odometry":
        from dvlo4d.evaluation.evaluate import load_module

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

    def _lidar_to_image(self, calib: Calib | None) -> np.ndarray:
        """(N_c, 3, 4) projections; a calib given once is kept for the following frames."""
        calib = calib if calib is not None else self.calib
        if calib is None:
            raise ValueError("Odometry.step needs a calib (KittiCalib or (N_c, 3, 4) projections) once")
        self.calib = calib
        P = calib.lidar_to_image2 if isinstance(calib, KittiCalib) else np.asarray(calib, np.float64)
        P = P.reshape(-1, 3, 4)
        if len(P) != self.module.cfg.model.num_cameras:
            raise ValueError(f"calib has {len(P)} camera(s), the model {self.module.cfg.model.num_cameras}")
        return P

    def _encode(self, scan: np.ndarray, images: list[np.ndarray], calib: Calib | None):
        """The network's encoding of one frame, preprocessed by the same transform as
        ``dvlo4d evaluate`` (range crop, projection, image scale and padding)."""
        pts = np.asarray(scan, np.float32)
        if pts.shape[1] == 3:
            pts = np.concatenate([pts, np.zeros_like(pts[:, :1])], 1)
        raw = RawClip("online", "online", np.zeros(1, np.int64), [pts], [images], None,
                      self._lidar_to_image(calib), np.eye(4))
        x = self.transform(raw)
        d = self.device
        return self.module.net.encode(x["grids"][:1].to(d), x["images"][:1].to(d),
                                      x["lidar_to_image"][:1].to(d), x["image_size"][None].to(d))

    @torch.no_grad()
    def step(self, scan: np.ndarray, image: np.ndarray | list[np.ndarray], calib: Calib | None = None) -> np.ndarray:
        """Add a frame (scan (N, 4) or (N, 3) float32 LiDAR points; image uint8 RGB (h, w, 3), or
        a list of N_c images in the calib's camera order) and return its accumulated (4, 4) LiDAR
        pose relative to the first frame."""
        images = [np.asarray(im) for im in image] if isinstance(image, (list, tuple)) else [np.asarray(image)]
        frame = self._encode(scan, images, calib)
        if self._previous is None:
            pose = np.eye(4)
        else:
            out = self.module.net.estimate(self._previous, frame, self._memory)
            self._memory = out.memory
            pose = self._poses[-1] @ predicted_pose(out)[0].double().cpu().numpy()
        self._previous = frame
        self._poses.append(pose)
        return pose
