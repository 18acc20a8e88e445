"""Cylindrical projection of LiDAR scans onto the H x W grid, and camera projection.

The cylindrical ("spherical ring") grid of EfficientLO-Net (IRMVLab/EfficientLO-Net): column
``floor((pi - atan2(y, x)) / dtheta)`` with ``dtheta = 2 pi / W`` (column 0 looks backwards, +x is
column W/2), row from the elevation over the fixed vertical FOV. Each pixel keeps the NEAREST
point (TensorFlow EfficientLO-Net; the PyTorch port's plain scatter is undefined on duplicates),
chosen deterministically. Empty pixels are zeros and count as invalid everywhere.

Deviation from the reference, on purpose: EfficientLO-Net computes ``row = H - int(t)``, which
leaves row 0 empty and folds two rings into the bottom row. We use ``row = (H - 1) - round(t)``
with ``t = (elevation - fov_down) / dphi`` and ``dphi = (fov_up - fov_down) / (H - 1)``, so rows
0..H-1 are all usable and the +2.0 deg / -24.8 deg limits are row centres.
"""

from __future__ import annotations

import math

import torch


def cylindrical_pixels(
    xyz: torch.Tensor, H: int, W: int, fov_up_deg: float = 2.0, fov_down_deg: float = -24.8
) -> tuple[torch.Tensor, torch.Tensor]:
    """(row, col) long tensors (...,) of points (..., 3), clamped to the grid."""
    x, y, z = xyz.unbind(-1)
    rng = xyz.norm(dim=-1).clamp_min(1e-9)
    dtheta = 2.0 * math.pi / W
    col = torch.floor((math.pi - torch.atan2(y, x)) / dtheta).long().clamp(0, W - 1)
    down, up = math.radians(fov_down_deg), math.radians(fov_up_deg)
    dphi = (up - down) / max(H - 1, 1)
    t = (torch.asin((z / rng).clamp(-1.0, 1.0)) - down) / dphi
    row = ((H - 1) - torch.round(t)).long().clamp(0, H - 1)
    return row, col


def project_to_grid(
    xyz: torch.Tensor,
    H: int,
    W: int,
    fov_up_deg: float = 2.0,
    fov_down_deg: float = -24.8,
    valid: torch.Tensor | None = None,
    features: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Scatter points onto the cylindrical grid, nearest point per pixel.

    Args:
        xyz: (B, N, 3) points; all-zero rows are treated as invalid.
        valid: optional (B, N) bool mask of points to use (ANDed with "xyz != 0").
        features: optional (B, N, C) features moved with the points (differentiable).
    Returns:
        grid (B, H, W, 3) xyz of the kept points (zeros where empty) and, if ``features`` was
        given, (B, H, W, C) their features. Gradients flow to ``xyz`` and ``features``.
    """
    B, N, _ = xyz.shape
    ok = xyz.detach().abs().sum(-1) > 0
    if valid is not None:
        ok = ok & valid
    row, col = cylindrical_pixels(xyz.detach(), H, W, fov_up_deg, fov_down_deg)
    pix = row * W + col + torch.arange(B, device=xyz.device)[:, None] * (H * W)  # (B, N) flat
    pix = torch.where(ok, pix, torch.full_like(pix, B * H * W))  # invalid -> a dump slot
    rng = xyz.detach().norm(dim=-1).reshape(-1)
    pix = pix.reshape(-1)
    slots = B * H * W + 1
    nearest = torch.full((slots,), float("inf"), device=xyz.device, dtype=rng.dtype)
    nearest.scatter_reduce_(0, pix, rng, reduce="amin")
    is_min = rng == nearest[pix]
    # ties (equal ranges) -> the lowest point index, so the result never depends on the device
    idx = torch.arange(B * N, device=xyz.device)
    first = torch.full((slots,), B * N, device=xyz.device, dtype=torch.long)
    first.scatter_reduce_(0, pix[is_min], idx[is_min], reduce="amin")
    winners = first[: B * H * W]  # (B*H*W,) point index per pixel, B*N when empty
    has = winners < B * N
    flat_xyz = xyz.reshape(B * N, 3)
    grid = torch.zeros(B * H * W, 3, dtype=xyz.dtype, device=xyz.device)
    grid[has] = flat_xyz[winners[has]]
    out_feat = None
    if features is not None:
        C = features.shape[-1]
        out_feat = torch.zeros(B * H * W, C, dtype=features.dtype, device=features.device)
        out_feat[has] = features.reshape(B * N, C)[winners[has]]
        out_feat = out_feat.reshape(B, H, W, C)
    return grid.reshape(B, H, W, 3), out_feat


def project_to_image(xyz: torch.Tensor, lidar_to_image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates and depth of LiDAR points in a camera.

    Args:
        xyz: (..., N, 3) LiDAR-frame points.
        lidar_to_image: (..., 3, 4) projection, ``P2 @ Tr`` for KITTI image_2.
    Returns:
        uv (..., N, 2) pixel coordinates (u right, v down) and depth (..., N) along the optical axis.
    """
    hom = torch.cat([xyz, torch.ones_like(xyz[..., :1])], dim=-1)
    p = hom @ lidar_to_image.transpose(-1, -2)  # (..., N, 3)
    depth = p[..., 2]
    uv = p[..., :2] / depth.unsqueeze(-1).clamp_min(1e-5)
    return uv, depth
