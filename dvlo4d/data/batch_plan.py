"""The global batch: how many clips one optimizer step sees, and how they are split over ranks.

Lightning's convention is followed: ``data.batch_size`` is the batch of one rank (one
device), so the effective batch is ``batch_size x devices x num_nodes`` (Lightning docs, "Speed
up model training" / FAQ "effective batch size"). ``data.global_batch_size`` fixes the effective
batch instead, whatever the world size: each rank then takes ``global / world`` clips per
optimizer step, as ``accumulation`` micro-batches of ``per_rank`` clips when ``data.batch_size`` is
smaller (the memory of one rank holds ``per_rank`` clips' activations at a time)::

    global_batch = per_rank x world_size x accumulation

The paper trains batch 8 on one GPU (Section IV-B); ``global_batch_size: 8`` in
``conf/experiment/kitti_paper.yaml`` gives the same optimizer steps per epoch, and the same clips
per step, on 1, 2, 4 or 8 GPUs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dvlo4d.errors import ConfigError


@dataclass(frozen=True)
class BatchPlan:
    """Clips per optimizer step: ``per_rank`` clips per micro-batch, ``accumulation`` micro-batches
    per rank and step, on ``world_size`` ranks."""

    per_rank: int
    accumulation: int
    world_size: int

    @property
    def rank_step_clips(self) -> int:
        """Clips one rank reads for one optimizer step (the loader's batch)."""
        return self.per_rank * self.accumulation

    @property
    def global_batch(self) -> int:
        return self.per_rank * self.accumulation * self.world_size


def plan_batches(batch_size: int, global_batch_size: int | None, world_size: int) -> BatchPlan:
    """The plan of ``data.batch_size`` (per rank) and ``data.global_batch_size`` (or None: per rank
    x world size) on ``world_size`` ranks; raises :class:`ConfigError` naming the numbers when the
    global batch cannot be split evenly."""
    if world_size < 1:
        raise ConfigError(f"world size must be >= 1, got {world_size}")
    if global_batch_size is None:
        return BatchPlan(int(batch_size), 1, int(world_size))
    if global_batch_size % world_size:
        raise ConfigError(
            f"data.global_batch_size={global_batch_size} is not divisible by the world size {world_size} "
            f"(devices x nodes): choose a global batch that is a multiple of {world_size}, or another number of GPUs"
        )
    rank_clips = global_batch_size // world_size
    per_rank = min(int(batch_size), rank_clips)
    if rank_clips % per_rank:
        raise ConfigError(
            f"data.global_batch_size={global_batch_size} on {world_size} rank(s) is {rank_clips} clips per rank, "
            f"not a multiple of data.batch_size={batch_size} (the micro-batch of gradient accumulation): set "
            f"data.batch_size to a divisor of {rank_clips}"
        )
    return BatchPlan(per_rank, rank_clips // per_rank, int(world_size))


def batch_plan_of(data: Any, world_size: int) -> BatchPlan:
    """The plan of a data section (:class:`dvlo4d.data.config.DataConfig`) on ``world_size`` ranks."""
    return plan_batches(data.batch_size, data.global_batch_size, world_size)
