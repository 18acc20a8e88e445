"""Small :class:`~dvlo4d.data.clip_batch.ClipBatch` values built by hand, for tests that need a
batch without a shard set."""

from __future__ import annotations

import torch

from dvlo4d.data.clip_batch import ClipBatch, ReadReport


def clip_batch(
    clips: int = 2,
    pairs: int = 2,
    grid_hw: tuple[int, int] = (4, 8),
    image_hw: tuple[int, int] = (4, 8),
    cameras: int = 1,
    sub_clip_len: int = 1,
    read: ReadReport | None = None,
    **tensors: torch.Tensor,
) -> ClipBatch:
    """B ``clips`` of T ``pairs``: every tensor numbered through (so that a wrong slice shows),
    or the ``tensors`` given; keys ``c0, c1, ...`` of sequence ``00``."""
    F = pairs + 1

    def numbered(*shape: int) -> torch.Tensor:
        return torch.arange(torch.Size(shape).numel(), dtype=torch.float32).reshape(shape)

    made = {
        "grids": numbered(clips, F, 3, *grid_hw),
        "images": numbered(clips, F, cameras, 3, *image_hw),
        "lidar_to_image": numbered(clips, F, cameras, 3, 4),
        "image_size": torch.tensor(image_hw).expand(clips, cameras, 2).clone(),
        "rel_poses": numbered(clips, pairs, 4, 4),
        "frame_index": torch.arange(F).expand(clips, F).clone(),
    }
    made.update(tensors)
    return ClipBatch(
        **made,
        keys=[f"c{i}" for i in range(clips)],
        sequence=["00"] * clips,
        sub_clip_len=sub_clip_len,
        read=read if read is not None else ReadReport(),
    )
