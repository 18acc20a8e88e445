"""A trained network with the config it was trained with, and how it walks a clip's frame pairs.

Below both :mod:`dvlo4d.training` (the LightningModule trains through :func:`walk_pairs`) and
:mod:`dvlo4d.evaluation` (which scores a :class:`TrainedNetwork` read by
:func:`dvlo4d.checkpoint.load_trained`, or the LightningModule itself: anything with ``cfg`` and
``net``). A batch is a :class:`dvlo4d.data.clip_batch.ClipBatch` of B clips of T pairs
(docs/INTERFACES.md), read here by its fields (the network package does not import the data
package): ``grids`` (B, T+1, ...), ``images``, ``lidar_to_image``, ``image_size``, ``pairs``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import torch

from dvlo4d.geometry import qt_to_matrix
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.network import DVLO4D


class WithNetwork(Protocol):
    """What evaluation needs of a model: the full config (``cfg.data``, ``cfg.model``,
    ``cfg.run``) and the network."""

    cfg: Any
    net: DVLO4D


@dataclass
class TrainedNetwork:
    """The network of a checkpoint and the (validated) config it was trained with."""

    cfg: Any  # the full config, the typed dvlo4d.config.Config
    net: DVLO4D

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def eval(self) -> TrainedNetwork:
        self.net.eval()
        return self

    def predict_chunk(self, batch: Any, memory: Any) -> tuple[torch.Tensor, Any]:
        return predict_chunk(self.net, batch, memory)


def predicted_pose(out: Any) -> torch.Tensor:
    """The network's final estimate (q^re, t^re) as (B, 4, 4)."""
    return qt_to_matrix(out.q_re, out.t_re)


def frame_inputs(batch: Any, i: int) -> FrameInputs:
    """Frame i of every clip of a batch (:class:`dvlo4d.data.clip_batch.ClipBatch`)."""
    return FrameInputs(batch.grids[:, i], batch.images[:, i], batch.lidar_to_image[:, i], batch.image_size)


def encode_frame(net: DVLO4D, batch: Any, i: int) -> Any:
    """Encoding of frame i of every clip of the batch (point + image pyramids, fused)."""
    return net.encode(frame_inputs(batch, i))


def walk_pairs(
    net: DVLO4D, batch: Any, start: int, stop: int, memory: Any, hide_memory: bool = False
) -> tuple[list[Any], Any]:
    """Network outputs of pairs ``start..stop-1``, the memory carried through; each frame is
    encoded once (a frame is the current frame of one pair and the previous of the next).
    ``hide_memory``: every pair sees empty banks (the memory warm-up of training)."""
    outs = []
    prev = encode_frame(net, batch, start)
    for i in range(start, stop):
        cur = encode_frame(net, batch, i + 1)
        if hide_memory:
            memory = memory.reset(torch.ones(memory.batch_size, dtype=torch.bool, device=memory.device))
        out = net.estimate(prev, cur, memory)
        outs.append(out)
        memory, prev = out.memory, cur
    return outs, memory


def chunk_memory(net: Any, memory: Any, clip_start: bool, batch_size: int, device: Any) -> Any:
    """The memory banks a chunk of pairs starts from, the one rule of every walker (training,
    validation, ``dvlo4d evaluate``, the online :class:`~dvlo4d.odometry.Odometry`): empty at a
    clip's first frame (a training clip, a sequence's first chunk or the one after a skipped
    chunk, the first frame online; Section III-E), else what the previous chunk left."""
    return net.init_memory(batch_size, device) if clip_start or memory is None else memory


def predict_chunk(net: DVLO4D, batch: Any, memory: Any) -> tuple[torch.Tensor, Any]:
    """Relative poses (B, T, 4, 4) of every pair of a chunk, the memory carried through."""
    outs, memory = walk_pairs(net, batch, 0, batch.pairs, memory)
    return torch.stack([predicted_pose(out) for out in outs], dim=1), memory
