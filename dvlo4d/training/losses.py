"""The supervised pose losses of Section III-E: per level (Eq. 8), refined (Eq. 9) and the
Collective Average Loss over the frames of a sub-clip (Eq. 10)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dvlo4d.geometry import matrix_to_quat
from dvlo4d.model.precision import float32_region


def translation_error(t_gt: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Mean over batch and components of ``sqrt((t - t_gt)^2 + 1e-10)``: the element-wise L1 of
    Eq. 8, smoothed at 0 exactly as EfficientLO-Net's ``get_loss`` (IRMVLab/EfficientLO-Net)."""
    return torch.sqrt((t - t_gt) ** 2 + 1e-10).mean()


def rotation_error(q_gt: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Batch mean of ``|| q_gt - q/|q| ||_2`` (Eq. 8), quaternions (B, 4) scalar-first."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-10)
    return torch.sqrt(((q_gt - q) ** 2).sum(-1) + 1e-10).mean()


class PoseLoss(nn.Module):
    """Eq. 8/9: ``L = e_t exp(-k_t) + k_t + e_q exp(-k_q) + k_q`` with learnable k_t, k_q shared by
    every level (initial values 0.0 and -2.5, Section IV-B)."""

    def __init__(self, k_t_init: float = 0.0, k_q_init: float = -2.5):
        super().__init__()
        self.k_t = nn.Parameter(torch.tensor(float(k_t_init)))
        self.k_q = nn.Parameter(torch.tensor(float(k_q_init)))

    @float32_region
    def forward(self, q_gt: torch.Tensor, t_gt: torch.Tensor, q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        e_t = translation_error(t_gt, t)
        e_q = rotation_error(q_gt, q)
        return e_t * torch.exp(-self.k_t) + self.k_t + e_q * torch.exp(-self.k_q) + self.k_q


@dataclass
class FrameLosses:
    """The losses of one frame pair: per level (coarsest first), refined, and their weighted sum."""

    levels: list[torch.Tensor]
    refined: torch.Tensor | None
    total: torch.Tensor


@float32_region
def pose_targets(rel_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Canonical ground-truth quaternion (B, 4) and translation (B, 3) of (B, 4, 4) targets."""
    return matrix_to_quat(rel_pose[..., :3, :3]), rel_pose[..., :3, 3]


def frame_loss(
    pose_loss: PoseLoss,
    rel_pose_gt: torch.Tensor,
    q_levels: list[torch.Tensor],
    t_levels: list[torch.Tensor],
    q_re: torch.Tensor | None,
    t_re: torch.Tensor | None,
    alpha: list[float],
    beta: float,
) -> FrameLosses:
    """``sum_l alpha^l L^l + beta L_re`` for one frame (the summand of Eq. 10).

    ``q_levels``/``t_levels`` are ordered coarsest (l3) to finest (l0), like ``alpha``. Without
    the Temporal Update (``q_re is None``) the refined term is absent.
    """
    if len(alpha) != len(q_levels):
        raise ValueError(f"{len(alpha)} alpha weights for {len(q_levels)} pose levels")
    q_gt, t_gt = pose_targets(rel_pose_gt)
    levels = [pose_loss(q_gt, t_gt, q, t) for q, t in zip(q_levels, t_levels)]
    total = sum(a * l for a, l in zip(alpha, levels))
    refined = None
    if q_re is not None and t_re is not None:
        refined = pose_loss(q_gt, t_gt, q_re, t_re)
        total = total + beta * refined
    return FrameLosses(levels, refined, total)


def collective_average_loss(frames: list[FrameLosses]) -> torch.Tensor:
    """Eq. 10: ``L_CAL = (1 / T_s) sum_t (sum_l alpha^l L^l_t + beta L_re,t)`` over the T_s frames
    of a sub-clip. One pose per frame, so MOTR's clip-wide normalisation reduces to 1/T_s
    (MOTR, megvii-research/MOTR)."""
    if not frames:
        raise ValueError("a sub-clip needs at least one frame")
    return torch.stack([f.total for f in frames]).mean()


def loss_log_row(
    loss: torch.Tensor, frames: list[FrameLosses], grad_norm: torch.Tensor, pose_loss: PoseLoss
) -> dict[str, float]:
    """What one sub-clip's step logs: its CAL, the gradient norm, the learned weights k_t/k_q
    (Eq. 9) and the mean loss of each level, named l3 (coarsest) .. l0 (finest) as in the paper."""
    out = {"loss": loss.item(), "grad_norm": grad_norm.item(), "k_t": pose_loss.k_t.item(), "k_q": pose_loss.k_q.item()}
    levels = len(frames[0].levels)
    for j in range(levels):
        out[f"loss_l{levels - 1 - j}"] = float(np.mean([f.levels[j].item() for f in frames]))
    if frames[0].refined is not None:
        out["loss_refined"] = float(np.mean([f.refined.item() for f in frames]))
    return out
