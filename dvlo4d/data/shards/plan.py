"""Which clips a shard set holds (:func:`plan_clips`: the ``clips`` and ``sequences`` kinds of
:mod:`.format`), and a clip read straight from its dataset folder (:func:`read_source_clip`), the
reference a shard read must reproduce exactly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.data.shards.format import RawClip, clip_key
from dvlo4d.data.sources import FrameSource, KittiSource


@dataclass(frozen=True)
class ClipPlan:
    """A clip to write: sequence, first frame, number of frames."""

    sequence: str
    first_frame: int
    num_frames: int

    @property
    def key(self) -> str:
        return clip_key(self.sequence, self.first_frame)


def plan_clips(num_frames: int, seq: str, clip_len: int, stride: int, kind: str) -> tuple[list[ClipPlan], str | None]:
    """The clips of one sequence and a note when frames stay uncovered (None if all covered)."""
    if kind == "sequences":
        starts = range(0, max(num_frames - 1, 0), clip_len)
        plans = [ClipPlan(seq, s, min(clip_len, num_frames - 1 - s) + 1) for s in starts]
        note = None if plans else f"sequence {seq}: {num_frames} frame(s), no frame pair: not written"
        return plans, note
    plans = [ClipPlan(seq, s, clip_len + 1) for s in range(0, num_frames - clip_len, stride)]
    if not plans:
        return [], (
            f"sequence {seq}: {num_frames} frames is shorter than one clip of {clip_len + 1} frames: no clip written"
        )
    covered = plans[-1].first_frame + clip_len + 1
    note = None
    if covered < num_frames:
        note = f"sequence {seq}: the last {num_frames - covered} of {num_frames} frames are in no clip"
    return plans, note


def read_source_clip(source: FrameSource, first: int, num_frames: int, key: str | None = None) -> RawClip:
    """Frames ``first .. first + num_frames - 1`` of a sequence, read from its dataset folder."""
    idx = np.arange(first, first + num_frames, dtype=np.int64)
    rel = source.relative_poses(first, first + num_frames) if source.labeled else None
    # scan_bytes is validated by the source (FrameSource): parse without checking twice
    scans = [np.frombuffer(source.scan_bytes(int(i)), dtype="<f4").reshape(-1, 4) for i in idx]
    images = [[kitti.read_image(source.image_file(int(i), k)) for k in range(len(source.cameras))] for i in idx]
    return RawClip(
        key or clip_key(source.seq, first),
        source.seq,
        idx,
        scans,
        images,
        rel,
        np.stack([c.lidar_to_image for c in source.cameras]),
        np.array(source.lidar_to_reference),
    )


def read_kitti_clip(seq: kitti.KittiSequence, first: int, num_frames: int, key: str | None = None) -> RawClip:
    """Frames ``first .. first + num_frames - 1`` of a KITTI sequence as a :class:`RawClip`."""
    return read_source_clip(KittiSource(seq), first, num_frames, key)
