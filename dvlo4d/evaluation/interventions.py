"""Interventions on a trained network: change one thing at test time, keep the weights.

A module that does not help in an ablation is either a finding about the method or a bug; these
interventions ask a trained full model which of its parts its figures rest on (``dvlo4d study
--diagnose``). Each is a wrapper with the network's interface (``encode``, ``estimate``,
``init_memory``), so :func:`dvlo4d.evaluation.evaluate.predict_sequence` scores it unchanged:

* ``none``: the network as trained (the reference; it must give the study's own figure).
* ``image_noise``: every camera image replaced by Gaussian noise with the image's own
  per-channel mean and SD (Sparse Query Fusion, Section III-B: is the image branch used at all?).
* ``memory_reset``: the MFB and MPB emptied before every pair (Section III-D: the Temporal
  Interaction sees no history; what the memory is worth at test time).
* ``finest_pose``: the Temporal Update (Eq. 6-7) skipped: the finest level's ``(q^0, t^0)`` is
  the output and enters the MPB (the update vs the refinement it starts from).
* ``coarse_pose``: the coarsest level's pose is the output and enters the MPB: with the TIU on,
  the Temporal Interaction's initialisation (Eq. 4-5) with no refinement at all.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch
from torch import nn

from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.predict import TrainedNetwork, WithNetwork

INTERVENTIONS: dict[str, str] = {
    "none": "the network as trained",
    "image_noise": "camera images replaced by noise of the same per-channel mean and SD",
    "memory_reset": "memory banks emptied before every pair",
    "finest_pose": "Temporal Update skipped: the finest level's pose is the output",
    "coarse_pose": "only the coarsest level's pose (the TIU's initialisation, Eq. 4-5)",
}


class Intervened(nn.Module):
    """``net`` with one of :data:`INTERVENTIONS` applied; the same interface as
    :class:`dvlo4d.model.network.DVLO4D` for :func:`dvlo4d.model.predict.walk_pairs`."""

    def __init__(self, net: nn.Module, intervention: str, seed: int = 0) -> None:
        super().__init__()
        if intervention not in INTERVENTIONS:
            raise ValueError(f"unknown intervention {intervention!r}; known: {', '.join(INTERVENTIONS)}")
        self.net = net
        self.cfg = net.cfg
        self.intervention = intervention
        self._noise = torch.Generator().manual_seed(seed)

    def init_memory(self, batch_size: int, device: torch.device | str | None = None) -> Any:
        return self.net.init_memory(batch_size, device)

    def noise_like(self, image: torch.Tensor) -> torch.Tensor:
        """Gaussian noise with each image's per-channel mean and SD: (B, N_c, 3, h, w)."""
        mean = image.mean(dim=(-2, -1), keepdim=True)  # (B, N_c, 3, 1, 1)
        std = image.std(dim=(-2, -1), keepdim=True)
        noise = torch.randn(image.shape, generator=self._noise, dtype=torch.float32).to(image)
        return mean + std * noise

    def encode(self, frame: FrameInputs) -> Any:
        if self.intervention == "image_noise" and frame.image is not None:
            frame = replace(frame, image=self.noise_like(frame.image))
        return self.net.encode(frame)

    def estimate(self, prev: Any, cur: Any, memory: Any) -> Any:
        if self.intervention == "memory_reset":
            memory = memory.reset(torch.ones(memory.batch_size, dtype=torch.bool, device=memory.device))
        out = self.net.estimate(prev, cur, memory)
        level = {"finest_pose": -1, "coarse_pose": 0}.get(self.intervention)
        if level is None:
            return out
        q, t = out.q[level], out.t[level]  # (B, 4), (B, 3)
        return replace(out, q_re=q, t_re=t, memory=memory.push(out.e_ego, q, t))


def intervene(module: WithNetwork, intervention: str, seed: int = 0) -> TrainedNetwork:
    """``module`` (anything with ``cfg`` and ``net``) with ``intervention`` applied, in eval mode."""
    return TrainedNetwork(module.cfg, Intervened(module.net, intervention, seed).eval())
