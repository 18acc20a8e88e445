"""Validation of whole sequences in chunks (docs/INTERFACES.md): the memory banks carried from a
chunk to the next and emptied at a sequence's first chunk (:func:`~dvlo4d.model.predict.chunk_memory`),
every pair scored by the KITTI devkit metric per sequence, chunks that could not be read counted.

A submodule of :class:`~dvlo4d.training.lit.DVLO4DModule`, so its metric lives on the module's
device; it holds no parameters and nothing that a checkpoint stores.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from dvlo4d.data.clip_batch import ClipBatch, PaddingBatch
from dvlo4d.evaluation.validation_metric import OdometryMetric
from dvlo4d.model.predict import chunk_memory
from dvlo4d.training.ranks import sum_over_ranks

log = logging.getLogger(__name__)

Predict = Callable[[ClipBatch, Any], tuple[torch.Tensor, Any]]  # (batch, memory) -> (poses, memory)


class SequenceValidation(nn.Module):
    """Devkit t_rel/r_rel and per-pair RPE of each validation sequence, scored in the LiDAR frame
    (the camera-0 numbers of ``dvlo4d evaluate`` differ by ~5e-4 points: Tr's lever arm).
    ``start`` before a validation, ``score`` per chunk, ``finish`` after the last one."""

    def __init__(self) -> None:
        super().__init__()
        self.metric = OdometryMetric()
        self.results: dict[str, torch.Tensor] = {}  # the last validation's figures
        self._memory: Any = None  # what the previous chunk of the sequence left
        self._skipped: list[str] = []  # chunks of this validation that could not be read

    def start(self) -> None:
        self.metric.reset()
        self.results, self._memory, self._skipped = {}, None, []

    def score(self, net: Any, batch: ClipBatch | PaddingBatch, predict: Predict) -> None:
        """Predict and score one chunk (B sequences' consecutive pairs) with ``predict``."""
        self._skipped += batch.read.corrupt_keys
        if isinstance(batch, PaddingBatch):
            return  # nothing to score (a rank without a validation sequence, see ClipDataModule)
        rel = batch.rel_poses  # (B, T, 4, 4)
        memory = chunk_memory(net, self._memory, batch.clip_start, batch.clips, rel.device)
        pred, self._memory = predict(batch, memory)  # (B, T, 4, 4)
        frames = batch.frame_index[:, 1:]  # pair i ends at frame i+1
        for b in range(batch.clips):
            self.metric.update([batch.sequence[b]] * pred.shape[1], frames[b], pred[b], rel[b])

    def finish(self, step: int, device: torch.device) -> dict[str, torch.Tensor]:
        """The figures of every rank's pairs (``t_rel/<seq>``, ``t_rel_mean``, ...), with the
        counts ``sequences_scored`` and ``chunks_skipped``. A validation that skipped a chunk on
        any rank scored part of the set, a figure no other validation can be compared with: its
        ``t_rel_mean`` is inf, so it never ranks (top-k, early stopping) above a complete one."""
        results = self.metric.compute()
        skipped = sum_over_ranks(len(self._skipped), device)
        results["sequences_scored"] = torch.tensor(float(sum(k.startswith("t_rel/") for k in results)))
        results["chunks_skipped"] = torch.tensor(skipped)
        if skipped:
            log.warning(
                "validation at step %d: %d chunk(s) could not be read (%s); val/t_rel_mean is logged as inf",
                *(step, skipped, ", ".join(self._skipped[:5]) or "on another rank"),
            )
            results["t_rel_mean"] = torch.tensor(float("inf"))
        self.results, self._memory = results, None
        return results
