"""The batch contract between the data and the training code, typed (docs/INTERFACES.md).

A :class:`ClipBatch` holds B clips of T frame pairs (T + 1 frames, N_c cameras): the network's
inputs and targets as tensors, the clips' names, and apart from them the control fields: the
sub-clip length, where an evaluation chunk sits in its sequence (:class:`ChunkPosition`) and what
went wrong while it was read (:class:`ReadReport`). A rank with nothing to score gets a
:class:`PaddingBatch`, which carries only its read report.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch


@dataclass
class ReadReport:
    """What reading a batch met: corrupt clips or chunks (skipped, or replaced by a good clip of
    the batch) and clips a lost shard server could not deliver."""

    corrupt_skipped: int = 0  # corrupt clips replaced (training) or chunks skipped (evaluation) for this batch
    corrupt_keys: list[str] = field(default_factory=list)  # their keys
    corrupt_total: int = 0  # distinct corrupt keys this rank met so far (set by ClipDataModule)
    network_lost_keys: list[str] = field(default_factory=list)  # clips the network lost (streaming)
    network_error: str | None = None  # why


@dataclass
class ChunkPosition:
    """Where an evaluation chunk sits in its sequence: the memory is emptied at a first chunk."""

    index: int
    is_first: bool
    is_last: bool


@dataclass
class ClipBatch:
    """B clips of T pairs. Shapes: the table of docs/INTERFACES.md."""

    grids: torch.Tensor  # (B, T+1, 3, H, W) float32, xyz on the cylindrical grid, zeros = empty
    images: torch.Tensor  # (B, T+1, N_c, 3, h, w) float32, normalised, zero-padded
    lidar_to_image: torch.Tensor  # (B, T+1, N_c, 3, 4) float32, this frame's grid -> camera k's image
    image_size: torch.Tensor  # (B, N_c, 2) long, (height, width) of the valid image area
    rel_poses: torch.Tensor  # (B, T, 4, 4) float32, target of pair i (NaN: unlabeled)
    frame_index: torch.Tensor  # (B, T+1) long, source frame index of every frame
    keys: list[str]  # (B) clip keys
    sequence: list[str]  # (B) sequence ids
    sub_clip_len: int  # T_s
    chunk: ChunkPosition | None = None  # evaluation chunks only
    read: ReadReport = field(default_factory=ReadReport)

    @property
    def clips(self) -> int:
        return len(self.keys)

    @property
    def pairs(self) -> int:
        return int(self.rel_poses.shape[1])

    @property
    def clip_start(self) -> bool:
        """True where the batch starts its clips (training clips, a sequence's first chunk)."""
        return self.chunk is None or self.chunk.is_first

    def to(self, device: torch.device | str) -> ClipBatch:
        """The batch with its tensors on ``device`` (Lightning moves a batch itself)."""
        return replace(self, **{k: getattr(self, k).to(device) for k in TENSOR_FIELDS})

    def micro_batches(self, parts: int) -> list[ClipBatch]:
        """``parts`` batches of ``clips / parts`` consecutive clips each (gradient accumulation,
        :mod:`dvlo4d.data.batch_plan`), the control fields shared."""
        if parts == 1:
            return [self]
        if self.clips % parts:
            raise ValueError(f"a batch of {self.clips} clips does not split into {parts} micro-batches")
        b = self.clips // parts
        return [self.select(slice(a * b, (a + 1) * b)) for a in range(parts)]

    def select(self, clips: slice) -> ClipBatch:
        """The batch of the clips ``clips`` (a slice), the control fields shared."""
        tensors = {k: getattr(self, k)[clips] for k in TENSOR_FIELDS}
        return replace(self, **tensors, keys=self.keys[clips], sequence=self.sequence[clips])

    def pin_memory(self) -> ClipBatch:
        """Page-locked tensors (DataLoader ``pin_memory=True``)."""
        return replace(self, **{k: getattr(self, k).pin_memory() for k in TENSOR_FIELDS})


TENSOR_FIELDS = ("grids", "images", "lidar_to_image", "image_size", "rel_poses", "frame_index")


@dataclass
class PaddingBatch:
    """A batch with nothing to score: a rank without a validation sequence, or the chunks a rank
    skipped after its last good one (their count must still reach the total)."""

    read: ReadReport = field(default_factory=ReadReport)
