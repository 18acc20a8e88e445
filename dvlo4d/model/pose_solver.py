"""Weighted point-to-point pose solver: a closed-form alternative to the regression pose heads
of the refinement levels (``model.pose_solver: procrustes``; the paper and EfficientLO-Net
regress ``(dq, dt)`` with an FC head, Section III-C).

Each refinement level already holds, for every warped frame-1 point ``p_i``, its K_q nearest
frame-2 points and the attentive cost volume's embedding of them. With this solver the level
predicts, instead of a pose, *where* ``p_i`` lands in frame 2 and *how much* it counts:

* a soft correspondence ``y_i = sum_j a_ij q_j`` with ``a_ij = softmax_j(FC(h_ij))`` over the
  valid stage-1 neighbours (:meth:`AttentiveCostVolume.match`);
* a confidence ``c_i = softmax_i(FC([E'_i, M_i]))`` over the level's valid points;

and the residual pose is the weighted least-squares motion taking ``p`` onto ``y``, linearised
around the identity (one Gauss-Newton step of point-to-point ICP, as KISS-ICP iterates):

    minimise  sum_i c_i |p_i + w x p_i + dt - y_i|^2 + lambda |(w, dt)|^2
    A_i = [-[p_i]_x | I_3] (3, 6),  (sum_i c_i A_i^T A_i + lambda I) (w, dt) = sum_i c_i A_i^T (y_i - p_i)

and ``dq = exp(w / 2)``. The residual motions of a refinement level are small (a few degrees), where
the linearisation is exact to second order, and the next level corrects what is left. Learned
matching with a geometric pose step is DMLO's decomposition (Li et al., "DMLO: Deep Matching
LiDAR Odometry", IROS 2020) and DCP/DeepVCP's; it builds in that a turn moves far points further
than near ones, which an FC head must learn from data (``dvlo4d bench registration``: thousands of
steps on resampled scans for the tiny network).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from dvlo4d.geometry import quat_rotate
from dvlo4d.model.layers import masked_softmax
from dvlo4d.model.precision import compose_pose, float32_region


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): ``skew(a) @ b = a x b``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*v.shape, 3)


def axis_angle_to_quat(w: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) [w, x, y, z] of rotation vectors (..., 3), smooth at zero."""
    angle2 = w.square().sum(-1, keepdim=True)
    angle = angle2.clamp_min(1e-12).sqrt()
    half = 0.5 * angle
    # cos(a/2) and sin(a/2)/a, with their Taylor series near 0 (exact identity and gradient there)
    small = angle2 < 1e-8
    real = torch.where(small, 1.0 - angle2 / 8.0, torch.cos(half))
    scale = torch.where(small, 0.5 - angle2 / 48.0, torch.sin(half) / angle)
    return torch.cat([real, w * scale], -1)


@float32_region
def weighted_point_to_point(
    p: torch.Tensor, y: torch.Tensor, weights: torch.Tensor, damping: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The damped Gauss-Newton step ``(dq, dt)`` (B, 4), (B, 3) taking points p (B, N, 3) onto
    targets y (B, N, 3) under weights (B, N) (summing to 1, zeros where a point is not used)."""
    A = torch.cat([-skew(p), torch.eye(3, dtype=p.dtype, device=p.device).expand(*p.shape, 3)], -1)  # (B, N, 3, 6)
    wA = A * weights[..., None, None]
    H = torch.einsum("bnki,bnkj->bij", wA, A)  # (B, 6, 6)
    g = torch.einsum("bnki,bnk->bi", wA, y - p)  # (B, 6)
    H = H + damping * torch.eye(6, dtype=p.dtype, device=p.device)
    x = torch.linalg.solve(H, g)  # (B, 6)
    return axis_angle_to_quat(x[:, :3]), x[:, 3:]


class ProcrustesPoseSolver(nn.Module):
    """The pose of a refinement level from soft correspondences and learned confidences.

    ``iterations`` > 1 iterates like ICP: warp the points with the step so far, match them again
    (stage 1 of the cost volume only, :meth:`AttentiveCostVolume.rematch`) and take another step
    with the same confidences; each step is composed onto the last. One step removes only part of
    a coarse pose's error (its linearisation and the matches' window); the rest would be carried
    to the next frame as drift.
    """

    def __init__(self, *, dim: int, damping: float, iterations: int = 1) -> None:
        super().__init__()
        self.damping = damping
        self.iterations = iterations
        self.confidence = nn.Linear(2 * dim, 1)

    def forward(
        self,
        xyz: torch.Tensor,
        matches: torch.Tensor,
        matched: torch.Tensor,
        embedding: torch.Tensor,
        mask: torch.Tensor,
        rematch: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3) warped frame-1 points, matches (B, N, 3) their soft correspondences,
        matched (B, N) bool (a valid point with at least one candidate), embedding/mask (B, N, D)
        the level's ``E'`` and ``M``; ``rematch(xyz (B, N, 3)) -> (matches, matched)`` matches moved
        points again (needed when ``iterations`` > 1) -> residual (dq (B, 4), dt (B, 3))."""
        logits = self.confidence(torch.cat([embedding, mask], -1)).squeeze(-1)  # (B, N)
        dq, dt = weighted_point_to_point(xyz, matches, masked_softmax(logits, matched, dim=1), self.damping)
        for _ in range(self.iterations - 1):
            if rematch is None:
                raise ValueError("solver iterations > 1 need a rematch function")
            moved = quat_rotate(dq[:, None], xyz) + dt[:, None]  # (B, N, 3)
            matches, matched = rematch(moved)
            step_q, step_t = weighted_point_to_point(
                moved, matches, masked_softmax(logits, matched, dim=1), self.damping
            )
            dq, dt = compose_pose(step_q, step_t, dq, dt)
        return dq, dt
