"""Frames and sequences of a KITTI-layout world, ready to pair.

A :class:`Frame` is one frame through the data config's transform (range crop, image scale and
padding); a :class:`Sequence` its frames and relative poses, read at once or, for KITTI-size
frames (6 MB once the image is padded), when drawn (:class:`LazyFrames`, a small cache).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

FRAME_CACHE = 48  # KITTI-size frames kept in memory per process


@dataclass
class Frame:
    """One frame, ready to move: points (N, 3) float32 (LiDAR frame, after the range crop), the
    image (N_c, 3, h, w), its projections (N_c, 3, 4) and image sizes (N_c, 2)."""

    xyz: np.ndarray
    image: torch.Tensor
    lidar_to_image: np.ndarray
    image_size: np.ndarray


@dataclass
class Sequence:
    """Frames of a labelled sequence and ``rel`` (F-1, 4, 4): ``rel[i]`` maps frame i+1 into frame i.
    ``frames`` is a list, or a :class:`LazyFrames` that reads them when asked."""

    frames: Any
    rel: np.ndarray


def _frame_reader(root: Path, seq: str, cfg: Any):
    """(number of frames, frame i -> :class:`Frame`, relative poses) of KITTI-layout sequence
    ``seq``, through the data config's transform (range crop, image scale and padding)."""
    from dvlo4d.data import kitti
    from dvlo4d.data.sources import KittiSource
    from dvlo4d.data.transforms import image_scale_matrix, prepare_image, range_crop, resize_image, scaled_size

    source = KittiSource(kitti.open_sequence(root, seq))
    d = cfg.data

    def read(i: int) -> Frame:
        raw = source.sequence.image(i)
        new = scaled_size(raw.shape[:2], float(d.image_scale))
        image = prepare_image(resize_image(raw, float(d.image_scale)), int(d.image_h), int(d.image_w))
        P = image_scale_matrix(raw.shape[:2], new) @ source.cameras[0].lidar_to_image
        return Frame(
            range_crop(source.sequence.scan(i)[:, :3], float(d.crop_radius)), image[None], P[None], np.array([new])
        )

    return len(source), read, source.relative_poses(0, len(source))


class LazyFrames:
    """A sequence's frames read from disk when indexed, the ``cache`` most recent kept (the same
    object while cached)."""

    def __init__(self, count: int, read: Any, cache: int = FRAME_CACHE):
        self._count, self._read, self._cache, self._kept = count, read, cache, OrderedDict()

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, i: int) -> Frame:
        i = int(i)
        if not -self._count <= i < self._count:
            raise IndexError(i)
        i %= self._count
        if i in self._kept:
            self._kept.move_to_end(i)
            return self._kept[i]
        frame = self._kept[i] = self._read(i)
        if len(self._kept) > self._cache:
            self._kept.popitem(last=False)
        return frame

    def __iter__(self):
        return (self[i] for i in range(self._count))


def load_sequence(root: Path, seq: str, cfg: Any, lazy: bool = False) -> Sequence:
    """Frames of KITTI-layout sequence ``seq`` under ``root``, through the data config's transform
    (range crop, image scale and padding); ``lazy``: read each frame when drawn (:class:`LazyFrames`)."""
    count, read, rel = _frame_reader(root, seq, cfg)
    return Sequence(LazyFrames(count, read) if lazy else [read(i) for i in range(count)], rel)
