"""The explicit memory of the Temporal Interaction and Update module (Section III-D).

Memory Feature Bank (MFB): the ego features ``E_ego`` of the last T_h frames. Memory Pose Bank
(MPB): their refined poses ``(q^re, t^re)``. Both are sliding windows, oldest entry first and
newest at index T_h - 1; at T = 0 they are zeros with an all-False validity mask, and pushing a
frame into a full bank drops the oldest one. The state is a plain, immutable value passed in and
out of the network (no module state): every method returns a new object, so training,
evaluation and an online API can all drive it without aliasing surprises.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class SlidingWindowBank:
    """A FIFO of the last T_h per-frame vectors of each batch element.

    values: (B, T_h, C), zeros where empty; valid: (B, T_h) bool. Index T_h - 1 is the newest
    entry; valid entries are always the newest ones (a right-aligned window).
    """

    values: torch.Tensor
    valid: torch.Tensor

    @classmethod
    def empty(
        cls, batch_size: int, length: int, dim: int, device: torch.device | str | None = None
    ) -> SlidingWindowBank:
        """An all-invalid bank of zeros (B, T_h, C): the banks at T = 0."""
        return cls(
            torch.zeros(batch_size, length, dim, device=device),
            torch.zeros(batch_size, length, dtype=torch.bool, device=device),
        )

    def push(self, value: torch.Tensor) -> SlidingWindowBank:
        """A new bank with ``value`` (B, C) appended as newest and the oldest entry dropped."""
        values = torch.cat([self.values[:, 1:], value.unsqueeze(1).to(self.values.dtype)], 1)
        valid = torch.cat([self.valid[:, 1:], torch.ones_like(self.valid[:, :1])], 1)
        return type(self)(values, valid)

    def reset(self, mask: torch.Tensor) -> SlidingWindowBank:
        """A new bank with the batch elements selected by ``mask`` (B,) bool emptied."""
        keep = ~mask.to(self.valid.device)
        return type(self)(self.values * keep[:, None, None].to(self.values.dtype), self.valid & keep[:, None])

    def detach(self) -> SlidingWindowBank:
        """The same bank cut from the autograd graph (truncated BPTT between sub-clips)."""
        return type(self)(self.values.detach(), self.valid)


class MemoryFeatureBank(SlidingWindowBank):
    """MFB: ``E_ego`` (B, T_h, D) of the last T_h frames."""


class MemoryPoseBank(SlidingWindowBank):
    """MPB: refined poses (B, T_h, 7) of the last T_h frames as ``(q, t)``."""

    @property
    def q(self) -> torch.Tensor:
        return self.values[..., :4]  # (B, T_h, 4)

    @property
    def t(self) -> torch.Tensor:
        return self.values[..., 4:]  # (B, T_h, 3)


@dataclass(frozen=True)
class MemoryState:
    """The temporal memory of a batch: the MFB and the MPB, pushed together.

    Immutable: ``push``, ``reset`` and ``detach`` return new states and never modify this one
    (the previous pair's output keeps the memory it was computed with).
    """

    features: MemoryFeatureBank
    poses: MemoryPoseBank

    @classmethod
    def empty(
        cls, batch_size: int, history_len: int, feature_dim: int, device: torch.device | str | None = None
    ) -> MemoryState:
        """Empty MFB (B, T_h, feature_dim) and MPB (B, T_h, 7)."""
        return cls(
            MemoryFeatureBank.empty(batch_size, history_len, feature_dim, device),
            MemoryPoseBank.empty(batch_size, history_len, 7, device),
        )

    @property
    def valid(self) -> torch.Tensor:
        """(B, T_h) bool, True for frames in the banks."""
        return self.features.valid

    @property
    def batch_size(self) -> int:
        return self.valid.shape[0]

    @property
    def history_len(self) -> int:
        return self.valid.shape[1]

    @property
    def device(self) -> torch.device:
        return self.valid.device

    def push(self, e_ego: torch.Tensor, q: torch.Tensor, t: torch.Tensor) -> MemoryState:
        """Append one frame: e_ego (B, D), q (B, 4), t (B, 3)."""
        return MemoryState(self.features.push(e_ego), self.poses.push(torch.cat([q, t], -1)))

    def reset(self, mask: torch.Tensor) -> MemoryState:
        """A new state with the batch elements selected by ``mask`` (B,) bool emptied."""
        return MemoryState(self.features.reset(mask), self.poses.reset(mask))

    def detach(self) -> MemoryState:
        """A new state cut from the autograd graph."""
        return MemoryState(self.features.detach(), self.poses.detach())
