"""``ClipCache``: decoded, projected training clips kept in memory (``data.cache_mb``).

A training clip costs its PNG decodes, scan parsing and cylindrical projections every time it is
read. Without augmentation and LiDAR noise those are the same every epoch, so a data set that
fits in RAM (the demo world: ~270 MB) is read and projected once and then served from memory:
the loader's work per batch shrinks to stacking tensors, which frees the CPU for the step.

Only the forward clip is stored (float64 pair poses kept beside it); time reversal
(``data.reverse_prob``) is applied to the stored sample exactly as :func:`~dvlo4d.data.transforms.
reverse_clip` applies it to a raw clip (frames in reverse order, ``inv`` of the float64 poses), so
a served sample equals, bit for bit, what the transform computes from the shards. Clips beyond
the memory budget are transformed on every read, as without the cache.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from dvlo4d.data.shards import RawClip
from dvlo4d.data.transforms import ClipTransform, subsample
from dvlo4d.errors import ConfigError

FRAME_TENSORS = ("grids", "images", "lidar_to_image", "frame_index")  # reversed along their first axis


def _nbytes(sample: dict) -> int:
    return sum(v.numel() * v.element_size() for v in sample.values() if isinstance(v, torch.Tensor))


class ClipCache:
    """``cache(entry, epoch) -> sample`` for training clips (``entry.key``), at most ``max_mb`` MB.

    ``read_clip(entry) -> RawClip`` reads a clip; ``transform`` must be deterministic per frame
    (no augmentation, no LiDAR noise): that is checked here."""

    def __init__(self, read_clip: Callable[[Any], RawClip], transform: ClipTransform, max_mb: float):
        if transform.lidar_noise_sigma > 0:
            raise ConfigError("data.cache_mb needs data.lidar_noise_sigma=0: noisy scans differ every epoch")
        self.read_clip, self.transform = read_clip, transform
        self.max_bytes = int(max_mb * 2**20)
        self.bytes = 0
        self._clips: dict[str, tuple[dict, np.ndarray | None]] = {}
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._clips)

    def __call__(self, entry: Any, epoch: int) -> dict:
        stored = self._clips.get(entry.key)
        if stored is None:
            self.misses += 1
            raw = self.read_clip(entry)
            sample = self.transform(raw, epoch, False, entry.key)
            rel = subsample(raw, self.transform.frame_step).rel_poses  # float64, for exact reversal
            if self.bytes + _nbytes(sample) <= self.max_bytes:
                self._clips[entry.key] = (sample, rel)
                self.bytes += _nbytes(sample)
        else:
            self.hits += 1
            sample, rel = stored
        if self.transform.reversed(entry.key, epoch):
            return reverse_sample(sample, rel)
        return dict(sample)


def reverse_sample(sample: dict, rel: np.ndarray | None) -> dict:
    """A transformed, un-augmented clip played backwards (as ``reverse_clip`` before the
    transform): frame tensors in reverse order, pair poses ``inv(rel[F-2-i])`` from float64."""
    out = dict(sample)
    for k in FRAME_TENSORS:
        out[k] = sample[k].flip(0)
    if rel is None:
        out["rel_poses"] = sample["rel_poses"].clone()  # NaN, unlabeled
    else:
        out["rel_poses"] = torch.from_numpy(np.linalg.inv(rel[::-1]).astype(np.float32))
    return out
