"""Sparse Query Fusion (Section III-B, Eq. 1-2), global adaptive fusion and the fusion mask;
the local fusers Table VII compares SQF with are in :mod:`dvlo4d.model.local_fusion`.

The LiDAR points of a level are the queries: their features plus an embedding of their xyz.
Each query's reference point is its projection ``T_k(P_i)`` into every camera k (``P2 @ Tr``
for KITTI), normalised to [0, 1] of the (padded) image so the same reference serves every
feature level. Linear layers on the query give, per head, camera and sampling point j = 1..M,
an offset ``du`` (in pixels of the level, Deformable DETR, fundamentalvision/Deformable-DETR) and a weight
``alpha``; features are bilinearly sampled there (``grid_sample``).

Eq. 2 applies a multi-head cross-attention of the query over the sampled features. Taken
literally over the single vector ``F_sample^i`` of Eq. 1 the attention weight would be 1 for
every query, so we read the keys and values as the N_c x M sampled terms of Eq. 1 and keep
``alpha`` as the attention prior: per head,
``F_attn^i = sum_kj softmax_kj(q_i . k_ikj / sqrt(d) + logit alpha_ikj) v_ikj``,
which is exactly Eq. 1's ``sum_kj alpha_ikj F(T_k(P_i) + du_ikj)`` (after the value projection)
when the content term is zero, as it is at initialisation (zero query projection). The softmax
runs jointly over cameras and points, restricted to the cameras that see the point (the sum over
k of Eq. 1); a point seen by no camera is outside the fusion mask and stays LiDAR-only.

The global adaptive fusion follows the DVLO paper's formula (code: IRMVLab/DVLO),
``F_G = (A_P F_P + A_L F_L) / (A_P + A_L)`` with sigmoid gates, not the DELFlow code's softmax
of summed gates. Unlike the DVLO code (3.6) nothing is detached: the image branch is trained
through the fused features of both frames.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dvlo4d.model.layers import make_mlp, masked_softmax
from dvlo4d.model.local_fusion import ClusterFusion, PointSamplingFusion, WindowAttentionFusion
from dvlo4d.projection import project_to_image


def camera_references(
    xyz: torch.Tensor,
    valid: torch.Tensor,
    lidar_to_image: torch.Tensor,
    image_size: torch.Tensor,
    padded_hw: tuple[int, int],
    max_depth: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference points and fusion mask of LiDAR points in every camera.

    Args:
        xyz: (B, N, 3) points; valid: (B, N) bool (non-empty pixels).
        lidar_to_image: (B, N_c, 3, 4) projection into each camera's image.
        image_size: (B, N_c, 2) (height, width) of each camera's valid image area.
        padded_hw: (h, w) of the image tensor the features were computed from.
        max_depth: fusion range along the optical axis (DVLO's PC_AREA_SCOPE z <= 70.4 m).
    Returns:
        ref (B, N_c, N, 2) in [0, 1] of the padded image (x right, y down; pixel centres at
        integer uv, so ``(u + 0.5) / w`` matches ``grid_sample(align_corners=False)``), and the
        fusion mask (B, N_c, N) bool: the point is valid, in front of the camera within
        ``max_depth`` and inside the valid image area (DVLO ``pts_valid``, 3.2).
    """
    if image_size.shape[-2] != lidar_to_image.shape[-3]:  # no silent broadcast of one camera's size
        raise ValueError(f"image_size has {image_size.shape[-2]} cameras, lidar_to_image {lidar_to_image.shape[-3]}")
    uv, depth = project_to_image(xyz[:, None], lidar_to_image)  # (B, Nc, N, 2), (B, Nc, N)
    size = image_size.to(uv.dtype)  # (B, Nc, 2) as (h, w)
    u, v = uv.unbind(-1)
    in_view = (
        valid[:, None]
        & (depth > 1e-5)
        & (depth <= max_depth)
        & (u >= 0)
        & (u < size[..., 1:2])
        & (v >= 0)
        & (v < size[..., 0:1])
    )
    h, w = padded_hw
    ref = (uv + 0.5) / uv.new_tensor([w, h])
    return ref, in_view


class SparseQueryFusion(nn.Module):
    """Deformable sampling (Eq. 1) and multi-head cross-attention (Eq. 2) of LiDAR queries over
    the image features of one level."""

    def __init__(self, *, channels: int, image_channels: int, heads: int, points: int, cameras: int) -> None:
        super().__init__()
        self.heads, self.points, self.cameras = heads, points, cameras
        self.position = make_mlp(3, [channels, channels], activation="relu")
        self.sampling_offsets = nn.Linear(channels, heads * cameras * points * 2)
        self.attention_weights = nn.Linear(channels, heads * cameras * points)
        self.query_proj = nn.Linear(channels, channels)
        self.key_value = nn.Conv2d(image_channels, 2 * channels, 1)  # linear: commutes with sampling
        self.output_proj = nn.Linear(channels, channels)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        """Deformable DETR initialisation (fundamentalvision/Deformable-DETR): zero offset weights and a
        "star" of biases, head h pointing at angle 2 pi h / H, point j at (j + 1) pixels; zero
        attention weights (uniform sampling at first); xavier value/output projections. The
        query projection starts at zero so that the attention starts as Eq. 1."""
        H, Nc, M = self.heads, self.cameras, self.points
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(H, dtype=torch.float32) * (2.0 * math.pi / H)
        star = torch.stack([theta.cos(), theta.sin()], -1)  # (H, 2)
        star = star / star.abs().amax(-1, keepdim=True)
        radii = torch.arange(1, M + 1, dtype=torch.float32)  # (M,)
        bias = star[:, None, None, :] * radii[None, None, :, None]  # (H, 1, M, 2)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.expand(H, Nc, M, 2).reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.zeros_(self.query_proj.weight)
        nn.init.zeros_(self.query_proj.bias)
        for layer in (self.key_value, self.output_proj):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(
        self,
        features: torch.Tensor,
        xyz: torch.Tensor,
        image_features: torch.Tensor,
        ref: torch.Tensor,
        in_view: torch.Tensor,
    ) -> torch.Tensor:
        """F_attn of Eq. 2.

        Args:
            features: (B, N, C) LiDAR features F_P; xyz: (B, N, 3) their points.
            image_features: (B, N_c, C_img, h, w) the image level.
            ref: (B, N_c, N, 2) normalised reference points; in_view: (B, N_c, N) fusion mask.
        Returns:
            (B, N, C); queries outside every camera get a constant (masked by the caller).
        """
        B, N, C = features.shape
        Nc, _, h, w = image_features.shape[1:]
        if Nc != self.cameras:
            raise ValueError(f"SparseQueryFusion built for {self.cameras} cameras, got {Nc}")
        if ref.shape[:3] != (B, Nc, N) or in_view.shape != (B, Nc, N):
            # a (B, 1, ...) projection would otherwise broadcast camera 0's references to all cameras
            raise ValueError(
                f"references {tuple(ref.shape)} / fusion mask {tuple(in_view.shape)} do not match "
                f"{Nc} cameras of image features and {N} points (expected (B, N_c, N) = {(B, Nc, N)})"
            )
        H, M = self.heads, self.points
        d = C // H
        query = features + self.position(xyz)  # (B, N, C)
        offsets = self.sampling_offsets(query).view(B, N, H, Nc, M, 2)  # level pixels
        prior = self.attention_weights(query).view(B, N, H, Nc, M)  # logits of alpha
        loc = ref.permute(0, 2, 1, 3)[:, :, None, :, None, :] + offsets / offsets.new_tensor([w, h])
        grid = (2.0 * loc - 1.0).permute(0, 3, 2, 1, 4, 5).reshape(B * Nc * H, N, M, 2)
        kv = self.key_value(image_features.flatten(0, 1))  # (B*Nc, 2C, h, w)
        kv = kv.view(B, Nc, 2, H, d, h, w).transpose(2, 3).reshape(B * Nc * H, 2 * d, h, w)
        sampled = F.grid_sample(kv, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.view(B, Nc, H, 2, d, N, M).permute(3, 0, 5, 2, 1, 6, 4)  # (2, B, N, H, Nc, M, d)
        keys, values = sampled[0], sampled[1]
        q = self.query_proj(query).view(B, N, H, 1, 1, d)
        logits = (q * keys).sum(-1) / math.sqrt(d) + prior  # (B, N, H, Nc, M)
        mask = in_view.permute(0, 2, 1)[:, :, None, :, None].expand(B, N, H, Nc, M)
        attn = masked_softmax(logits.flatten(-2), mask.flatten(-2), dim=-1).view(B, N, H, Nc, M, 1)
        out = (attn * values).sum((3, 4))  # (B, N, H, d)
        return self.output_proj(out.reshape(B, N, C))


class GlobalAdaptiveFusion(nn.Module):
    """``F_G = (A_P * F_P + A_L * F_L) / (A_P + A_L)``, ``A_* = sigmoid(MLP(F_*))`` per channel
    (DVLO paper; IRMVLab/DVLO)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.gate_lidar = make_mlp(channels, [channels, channels], activation="leaky_relu")
        self.gate_image = make_mlp(channels, [channels, channels], activation="leaky_relu")

    def forward(self, lidar: torch.Tensor, fused: torch.Tensor) -> torch.Tensor:
        """lidar F_P (..., C), fused F_L = F_attn (..., C) -> F_G (..., C)."""
        a_p = torch.sigmoid(self.gate_lidar(lidar))
        a_l = torch.sigmoid(self.gate_image(fused))
        return (a_p * lidar + a_l * fused) / (a_p + a_l).clamp_min(1e-6)


def local_fusion(
    strategy: str,
    *,
    channels: int,
    image_channels: int,
    cameras: int,
    heads: int,
    points: int,
    window: int,
    region: list[int],
) -> nn.Module:
    """The local fuser of ``model.fusion`` (Table VII): ``"query"`` (SQF, the paper's), or one of
    the compared strategies of :mod:`dvlo4d.model.local_fusion`."""
    if strategy == "query":
        return SparseQueryFusion(
            channels=channels, image_channels=image_channels, heads=heads, points=points, cameras=cameras
        )
    if strategy == "attention":
        return WindowAttentionFusion(
            channels=channels, image_channels=image_channels, heads=heads, window=window, cameras=cameras
        )
    if strategy == "cnn":
        return PointSamplingFusion(channels=channels, image_channels=image_channels, cameras=cameras)
    if strategy == "clustering":
        return ClusterFusion(channels=channels, image_channels=image_channels, region=region, cameras=cameras)
    raise ValueError(f"no local fusion strategy {strategy!r}")


class LevelFusion(nn.Module):
    """One level of fusion: a local fuser (SQF or a Table VII alternative), the global adaptive
    fusion, and the fusion mask (points outside every camera keep their LiDAR features)."""

    def __init__(self, *, local: nn.Module, channels: int, max_depth: float) -> None:
        super().__init__()
        self.local = local
        self.global_fusion = GlobalAdaptiveFusion(channels)
        self.max_depth = max_depth

    def forward(
        self,
        features: torch.Tensor,
        xyz: torch.Tensor,
        image_features: torch.Tensor,
        lidar_to_image: torch.Tensor,
        image_size: torch.Tensor,
        padded_hw: tuple[int, int],
    ) -> torch.Tensor:
        """features (B, H, W, C), xyz (B, H, W, 3), image_features (B, N_c, C_img, h, w)
        -> fused features (B, H, W, C)."""
        B, Hl, Wl, C = features.shape
        f_p = features.reshape(B, Hl * Wl, C)
        pts = xyz.reshape(B, Hl * Wl, 3)
        valid = (pts != 0).any(-1)
        ref, in_view = camera_references(pts, valid, lidar_to_image, image_size, padded_hw, self.max_depth)
        f_local = self.local(f_p, pts, image_features, ref, in_view)
        f_g = self.global_fusion(f_p, f_local)
        fused = torch.where(in_view.any(1).unsqueeze(-1), f_g, f_p)  # fusion mask
        return fused.reshape(B, Hl, Wl, C)
