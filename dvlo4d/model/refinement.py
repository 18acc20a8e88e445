"""Iterative pose estimation (Section III-C): coarse embedding, learnable masks, pose heads, and
the warp-refinement over the levels (EfficientLO-Net, IRMVLab/EfficientLO-Net).

Frame 1 is the current frame and frame 2 the previous one: the pose ``(q, t)`` maps points of
the current frame into the previous frame, so warping frame 1 with it brings it onto frame 2.

Coarsest level L-1: the initial cost volume is built at level L-2 on the un-warped grids and
set-conv-pooled onto the level L-1 points (EfficientLO-Net's ``layer3_1``; the paper calls it
"the coarsest cost volume"); the mask ``M = MLP([f1, E])`` pools it into one vector, the ego
feature ``E_ego`` of Section III-D, from which a pose head (or the TIU) gives ``(q, t)^{L-1}``.

Each finer level l: warp the level's frame-1 points with the current pose
(``p' = q [0, p] q^-1 + t``), re-project them with their features onto the level grid, build the
cost volume against frame 2, up-sample the coarser embedding and mask, predict the new
embedding ``E'_l`` and mask ``M_l``, pool ``softmax(M_l) (.) E'_l`` over the valid points, and
compose the head's residual: ``q^l = dq q^{l+1}``, ``[0, t^l] = dq [0, t^{l+1}] dq^-1 + [0, dt]``.
With ``model.pose_solver: procrustes`` the residual comes from soft correspondences and learned
confidences instead of the head (:mod:`dvlo4d.model.pose_solver`); with ``point_to_plane`` from
re-matched point-to-plane steps onto frame 2's input grid, weighed by learned confidences
(:mod:`dvlo4d.model.point_to_plane`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from dvlo4d.geometry import quat_normalize, quat_rotate
from dvlo4d.model.cost_volume import AttentiveCostVolume
from dvlo4d.model.grouping import Neighbours, coarse_centres, gather_neighbours, group_window, valid_points
from dvlo4d.model.layers import init_pose_output, masked_softmax_pool, shared_mlp
from dvlo4d.model.photometric import PhotometricTarget
from dvlo4d.model.point_encoder import SetConv
from dvlo4d.model.point_to_plane import PlaneTarget, PointToPlanePoseSolver
from dvlo4d.model.pose_solver import ProcrustesPoseSolver
from dvlo4d.model.precision import compose_pose, float32_region
from dvlo4d.projection import project_to_grid


class LevelState(NamedTuple):
    """What a level hands to the next finer one.

    xyz: (B, H, W, 3) the level's frame-1 grid after its warp and re-projection.
    embedding: (B, H, W, D) the level's embedding ``E'``; mask: (B, H, W, D) its mask ``M``.
    pending_q, pending_t: (B, 4), (B, 3) the motion not yet applied to ``xyz``: warping ``xyz``
        with it moves the points into the frame of the next finer level's warp. At the coarsest
        level (un-warped grid) it is the absolute pose ``(q, t)^{L-1}``; at a refinement level it
        is the level's residual ``(dq, dt)``, the points having been warped with ``(q, t)^{l+1}``.
    """

    xyz: torch.Tensor
    embedding: torch.Tensor
    mask: torch.Tensor
    pending_q: torch.Tensor
    pending_t: torch.Tensor


def level_fov(
    fov_up_deg: float, fov_down_deg: float, input_rows: int, row_stride: int, level_rows: int
) -> tuple[float, float]:
    """Vertical FOV (up, down) in degrees whose ``level_rows`` rows sit on the strided input rows.

    Row i of a level is input row ``i * row_stride``, so its bottom row is at
    ``up - (level_rows - 1) * row_stride * dphi``. EfficientLO-Net re-projects onto the full
    input FOV instead, which shifts the coarse rows against the strided ones (its
    re-projection, IRMVLab/EfficientLO-Net); we keep the re-projected grid aligned with the encoder's grid.
    """
    dphi = (fov_up_deg - fov_down_deg) / max(input_rows - 1, 1)
    return fov_up_deg, fov_up_deg - (level_rows - 1) * row_stride * dphi


@float32_region
def warp_points(xyz: torch.Tensor, q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``q [0, p] q^-1 + t`` for grid points (B, H, W, 3) with q (B, 4), t (B, 3); empty stay 0."""
    B = xyz.shape[0]
    moved = quat_rotate(q.view(B, 1, 1, 4), xyz) + t.view(B, 1, 1, 3)
    return torch.where(valid_points(xyz).unsqueeze(-1), moved, torch.zeros_like(moved))


def warp_and_reproject(
    xyz: torch.Tensor, features: torch.Tensor, q: torch.Tensor, t: torch.Tensor, fov: tuple[float, float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a level's grid (B, H, W, 3) with its features (B, H, W, C) and scatter both back
    onto an H x W grid of vertical FOV ``fov`` (nearest point per pixel, differentiable)."""
    B, H, W, C = features.shape
    warped = warp_points(xyz, q, t).reshape(B, H * W, 3)
    grid, feats = project_to_grid(warped, H, W, fov[0], fov[1], features=features.reshape(B, H * W, C))
    return grid, feats


class PoseHead(nn.Module):
    """EfficientLO-Net pose head (IRMVLab/EfficientLO-Net): FC D -> hidden (no activation),
    dropout, then FC -> 4 (normalised quaternion) and FC -> 3 (translation). ``identity_init``
    starts the output at the identity pose (:func:`~dvlo4d.model.layers.init_pose_output`)."""

    def __init__(self, *, dim: int, hidden: int, dropout: float, identity_init: bool = False) -> None:
        super().__init__()
        self.fc = nn.Linear(dim, hidden)
        self.dropout_q = nn.Dropout(dropout)
        self.dropout_t = nn.Dropout(dropout)
        self.fc_q = nn.Linear(hidden, 4)
        self.fc_t = nn.Linear(hidden, 3)
        if identity_init:
            init_pose_output(self.fc_q, self.fc_t)

    @float32_region
    def forward(self, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pooled (B, D) -> q (B, 4) unit, t (B, 3); float32 under autocast (model/precision.py)."""
        x = self.fc(pooled)
        return quat_normalize(self.fc_q(self.dropout_q(x))), self.fc_t(self.dropout_t(x))


class EmbeddingUpsampler(nn.Module):
    """EfficientLO-Net ``set_upconv_module`` (IRMVLab/EfficientLO-Net): for every dense pixel,
    K random coarse neighbours in a window around ``(h // s_H, w // s_W)``;
    ``[xyz_k - xyz_i, f_k]`` -> MLP -> max over K -> concat dense features -> MLP."""

    def __init__(
        self,
        *,
        dense_channels: int,
        coarse_channels: int,
        dim: int,
        hidden: int,
        stride: list[int],
        window: list[int],
        k: int,
        radius: float,
        wrap: bool,
    ) -> None:
        super().__init__()
        self.stride, self.window, self.k, self.radius, self.wrap = tuple(stride), tuple(window), k, radius, wrap
        self.mlp1 = shared_mlp(3 + coarse_channels, [hidden, dim])
        self.mlp2 = shared_mlp(dim + dense_channels, [dim])

    def neighbours(self, dense_xyz: torch.Tensor, coarse_xyz: torch.Tensor) -> tuple[Neighbours, torch.Tensor]:
        """The coarse neighbours of every dense pixel and their offsets ``xyz_k - xyz_i`` (B, N, K, 3)."""
        B, H, W, _ = dense_xyz.shape
        nb = group_window(
            dense_xyz,
            coarse_xyz,
            coarse_centres(H, self.stride[0]),
            coarse_centres(W, self.stride[1]),
            self.window,
            self.k,
            self.radius,
            nearest=False,
            wrap=self.wrap,
            randomise=self.training,
        )
        return nb, gather_neighbours(coarse_xyz, nb.index) - dense_xyz.reshape(B, H * W, 1, 3)

    def groups_like(self, other: EmbeddingUpsampler) -> bool:
        """Whether ``other`` picks the same neighbours outside training (same window, K, radius)."""
        return (self.stride, self.window, self.k, self.radius, self.wrap) == (
            other.stride,
            other.window,
            other.k,
            other.radius,
            other.wrap,
        )

    def forward(
        self,
        dense_xyz: torch.Tensor,
        dense_feat: torch.Tensor,
        coarse_xyz: torch.Tensor,
        coarse_feat: torch.Tensor,
        grouping: tuple[Neighbours, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """dense (B, H, W, 3/C), coarse (B, Hc, Wc, 3/D) -> (B, H, W, dim), zeros at empty pixels;
        ``grouping``: :meth:`neighbours` of these points, when already found."""
        B, H, W, _ = dense_xyz.shape
        nb, rel = self.neighbours(dense_xyz, coarse_xyz) if grouping is None else grouping  # rel (B, N, K, 3)
        coarse = coarse_feat.reshape(B, -1, coarse_feat.shape[-1])  # (B, Nc, D)
        h = self.mlp1.grouped(rel, [(coarse, nb.index)], nb.mask)  # MLP([rel, f_k]) (B, N, K, dim)
        up = h.amax(dim=-2)  # the masked max: ReLU outputs (>= 0), zeros at invalid slots (MaskedSequential)
        out = self.mlp2(torch.cat([up, dense_feat.reshape(B, H * W, -1)], -1))  # (B, N, dim)
        out = out * valid_points(dense_xyz).reshape(B, H * W, 1)
        return out.reshape(B, H, W, -1)


class CoarseEmbedding(nn.Module):
    """Coarsest-level embedding and mask: the initial cost volume at level L-2, set-conv-pooled
    onto the level L-1 points (EfficientLO-Net ``cost_volume1`` + ``layer3_1``), and the mask
    ``M = MLP([f1, E])`` (``flow_predictor0``). ``E_ego`` is the mask-pooled embedding."""

    def __init__(
        self, *, coarse_channels: int, dim: int, hidden: int, cost_volume: AttentiveCostVolume, pool: SetConv
    ) -> None:
        super().__init__()
        self.cost_volume = cost_volume
        self.pool = pool
        self.predict_mask = shared_mlp(coarse_channels + dim, [hidden, dim])

    def forward(
        self,
        fine1: tuple[torch.Tensor, torch.Tensor],
        fine2: tuple[torch.Tensor, torch.Tensor],
        coarse1: tuple[torch.Tensor, torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """fine1/fine2: (xyz, features) of level L-2 of frames 1/2; coarse1: level L-1 of frame 1.
        Returns E (B, Hc, Wc, D), M (B, Hc, Wc, D) and E_ego (B, D)."""
        cost = self.cost_volume(fine1[0], fine1[1], fine2[0], fine2[1])  # (B, H, W, D) at L-2
        _, embedding = self.pool(fine1[0], cost)  # (B, Hc, Wc, D) at the L-1 points
        xyz_c, feat_c = coarse1
        B = xyz_c.shape[0]
        mask = self.predict_mask(torch.cat([feat_c, embedding], -1))
        valid = valid_points(xyz_c).reshape(B, -1)
        e_ego = masked_softmax_pool(
            embedding.reshape(B, -1, embedding.shape[-1]), mask.reshape(B, -1, mask.shape[-1]), valid
        )
        return embedding, mask, e_ego


class RefinementLevel(nn.Module):
    """One warp-refinement step at level l < L-1 (Section III-C; IRMVLab/EfficientLO-Net). The residual pose
    comes from ``head`` (the paper's) or, when it is None, from ``solver`` (soft correspondences
    of the cost volume, or point-to-plane steps onto frame 2's input grid); with both, the
    point-to-plane steps are damped toward the head's residual (``model.solver_prior: head``)."""

    def __init__(
        self,
        *,
        channels: int,
        dim: int,
        hidden: int,
        cost_volume: AttentiveCostVolume,
        up_embedding: EmbeddingUpsampler,
        up_mask: EmbeddingUpsampler,
        head: PoseHead | None = None,
        solver: ProcrustesPoseSolver | PointToPlanePoseSolver | None = None,
    ) -> None:
        super().__init__()
        if head is None and solver is None:
            raise ValueError("a refinement level needs a pose head or a pose solver")
        if head is not None and solver is not None and not isinstance(solver, PointToPlanePoseSolver):
            raise ValueError("a pose head beside a solver is the point-to-plane solver's prior only")
        self.cost_volume = cost_volume
        self.up_embedding = up_embedding
        self.up_mask = up_mask
        self.predict_embedding = shared_mlp(channels + 2 * dim, [hidden, dim])  # flow_predictor
        self.predict_mask = shared_mlp(channels + 2 * dim, [hidden, dim])  # flow_predictor_w
        self.head = head
        self.solver = solver

    def forward(
        self,
        frame1: tuple[torch.Tensor, torch.Tensor],
        frame2: tuple[torch.Tensor, torch.Tensor],
        coarse: LevelState,
        q: torch.Tensor,
        t: torch.Tensor,
        fov: tuple[float, float],
        planes: PlaneTarget | None = None,
        camera: PhotometricTarget | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, LevelState]:
        """Refine ``(q, t)`` (B, 4), (B, 3) from level l+1 with the (xyz, features) of level l of
        frames 1 and 2 ((B, H, W, 3), (B, H, W, C)); ``planes``: frame 2's input grid, needed by a
        point-to-plane solver; ``camera``: the pair's photometric terms for it (None: none).
        Returns ``(q^l, t^l)`` and the level state."""
        xyz1, feat1 = warp_and_reproject(frame1[0], frame1[1], q, t, fov)  # (B, H, W, 3), (B, H, W, C)
        soft_matches = isinstance(self.solver, ProcrustesPoseSolver)
        if not soft_matches:
            cost = self.cost_volume(xyz1, feat1, frame2[0], frame2[1])  # (B, H, W, D)
        else:
            cost, matches, matched = self.cost_volume.match(xyz1, feat1, frame2[0], frame2[1])  # +(B, N, 3), (B, N)
        coarse_xyz = warp_points(coarse.xyz, coarse.pending_q, coarse.pending_t)  # into the frame of this warp
        # outside training both up-samplers pick the same neighbours (a fixed scan order): found once
        shared = (
            None
            if self.training or not self.up_embedding.groups_like(self.up_mask)
            else self.up_mask.neighbours(xyz1, coarse_xyz)
        )
        up_e = self.up_embedding(xyz1, feat1, coarse_xyz, coarse.embedding, shared)
        up_m = self.up_mask(xyz1, feat1, coarse_xyz, coarse.mask, shared)
        embedding = self.predict_embedding(torch.cat([feat1, up_e, cost], -1))  # E'_l
        mask = self.predict_mask(torch.cat([feat1, up_m, cost], -1))  # M_l
        B, H, W, D = embedding.shape
        valid = valid_points(xyz1).reshape(B, H * W)
        if self.solver is None:
            dq, dt = self.head(masked_softmax_pool(embedding.reshape(B, H * W, D), mask.reshape(B, H * W, D), valid))
        elif not soft_matches:
            if planes is None:
                raise ValueError("a point-to-plane level needs frame 2's input grid (planes)")
            points = xyz1.reshape(B, H * W, 3)
            embedding_, mask_ = embedding.reshape(B, H * W, D), mask.reshape(B, H * W, D)
            prior = None if self.head is None else self.head(masked_softmax_pool(embedding_, mask_, valid))
            photometric = None if camera is None else camera.terms_for_level((q, t), self.solver.photometric_stride)
            dq, dt = self.solver(points, valid, embedding_, mask_, planes, prior, photometric)
        else:

            def rematch(moved: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # (B, N, 3), empty pixels kept empty
                moved = torch.where(valid.unsqueeze(-1), moved, torch.zeros_like(moved)).reshape(B, H, W, 3)
                again, found = self.cost_volume.rematch(moved, feat1, frame2[0], frame2[1])
                return again, found & valid

            dq, dt = self.solver(
                xyz1.reshape(B, H * W, 3),
                matches,
                matched & valid,
                embedding.reshape(B, H * W, D),
                mask.reshape(B, H * W, D),
                rematch,
            )
        q_l, t_l = compose_pose(dq, dt, q, t)
        return quat_normalize(q_l), t_l, LevelState(xyz1, embedding, mask, dq, dt)
