"""What a dataset reader hands to the shard writer: one sequence of frames with N_c cameras.

A :class:`FrameSource` is one sequence (a KITTI sequence, an Argoverse log): LiDAR scans in its
*LiDAR frame* (KITTI: the velodyne; Argoverse: the ego-vehicle frame the sweeps are stored in),
N_c cameras with a fixed projection each, and optionally the ground-truth poses. The shard writer
(:mod:`dvlo4d.data.shards`) only talks to this protocol, so every dataset ends in the same clip
format and everything downstream (transforms, network, evaluation) is dataset-agnostic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.geometry import kitti_relative_lidar_poses


@dataclass(frozen=True)
class CameraModel:
    """A camera of a sequence: its name and the (3, 4) projection ``uv ~ P @ [x_lidar; 1]`` of
    LiDAR-frame points to pixels (pixel centres at integer uv). KITTI image_2: ``P2 @ Tr``;
    Argoverse: ``K @ camera_SE3_egovehicle[:3]``."""

    name: str
    lidar_to_image: np.ndarray  # (3, 4) float64


class FrameSource(Protocol):
    """One sequence of a dataset, as the shard writer reads it."""

    seq: str  # sequence id of the shards: letters, digits, '-'
    folder: Path  # where it was read from (named in errors and in the manifest)
    cameras: list[CameraModel]  # N_c >= 1 cameras, in the order of the network's camera axis
    lidar_to_reference: np.ndarray  # (4, 4) LiDAR -> frame of the dataset's pose files (KITTI Tr; identity)

    def __len__(self) -> int: ...

    @property
    def labeled(self) -> bool:
        """True when ground-truth poses exist for every frame."""

    def scan_bytes(self, i: int) -> bytes:
        """Frame i's scan as little-endian float32 (x, y, z, intensity) rows, LiDAR frame (the
        KITTI ``.bin`` layout), validated: a bad file raises ``DataFormatError`` naming it."""

    def image_file(self, i: int, camera: int) -> Path:
        """The PNG/JPEG file of camera ``camera`` for frame i (stored in the shards unchanged)."""

    def relative_poses(self, first: int, stop: int) -> np.ndarray:
        """(stop - first - 1, 4, 4) float64: element k maps LiDAR points of frame first+k+1 into
        frame first+k. Only for labeled sources."""


class KittiSource:
    """A KITTI odometry sequence as a :class:`FrameSource` (one camera, image_2)."""

    def __init__(self, seq: kitti.KittiSequence):
        self.sequence = seq
        self.seq = seq.seq
        self.folder = seq.folder
        self.cameras = [CameraModel("image_2", seq.calib.lidar_to_image2)]
        self.lidar_to_reference = seq.calib.Tr

    def __len__(self) -> int:
        return len(self.sequence)

    @property
    def labeled(self) -> bool:
        return self.sequence.labeled

    def scan_bytes(self, i: int) -> bytes:
        path = self.sequence.scan_path(i)
        raw = path.read_bytes()
        kitti.decode_velodyne(raw, path)
        return raw

    def image_file(self, i: int, camera: int) -> Path:
        if camera != 0:
            raise IndexError(f"KITTI sequence {self.seq} has one camera (image_2), asked for camera {camera}")
        return self.sequence.image_path(i)

    def relative_poses(self, first: int, stop: int) -> np.ndarray:
        return kitti_relative_lidar_poses(self.sequence.poses[first:stop], self.sequence.calib.Tr)
