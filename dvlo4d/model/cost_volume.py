"""Attentive cost volume (Section III-C; EfficientLO-Net / PWCLO-Net, network_anchors.md 1.8).

Both frames are on the same level grid: frame 1 (the current frame, warped and re-projected
during refinement) and frame 2 (the previous frame).

* Stage 1, point-to-point: for each frame-1 point i the K_q nearest frame-2 points j in a window
  around the same pixel; ``h_ij = MLP1([Eu_ij, f1_i, f2_j])``,
  ``w_ij = softmax_j(MLP2([FC(Eu_ij), h_ij]))`` per channel, ``e_i = sum_j w_ij h_ij``.
* Stage 2, patch-to-patch: for each frame-1 point i, K random frame-1 neighbours k in a small
  window and radius; ``w_ik = softmax_k(MLP3([FC(Eu_ik), f1_i, e_k]))``,
  ``E_i = sum_k w_ik e_k``.

``Eu = [p, q, q - p, |q - p|]`` (10 values). Every MLP layer has BN + ReLU, the last one before
each softmax included (as the reference). Softmaxes run over valid neighbours only.
"""
from __future__ import annotations

import torch
from torch import nn

from dvlo4d.model.grouping import Neighbours, gather_neighbours, group_window, strided_centres
from dvlo4d.model.layers import masked_softmax, shared_mlp


def relative_encoding(centre: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """``[p, q, q - p, |q - p|]`` (B, N, K, 10) of centres (B, N, 3) and neighbours (B, N, K, 3)."""
    p = centre.unsqueeze(2).expand_as(neighbours)
    diff = neighbours - p
    dist = diff.square().sum(-1, keepdim=True).clamp_min(1e-12).sqrt()  # safe gradient at 0
    return torch.cat([p, neighbours, diff, dist], -1)


class AttentiveCostVolume(nn.Module):
    """Two-stage attentive cost volume on one level grid."""

    def __init__(
        self,
        *,
        channels1: int,
        channels2: int,
        dim: int,
        hidden: int,
        query_window: list[int],
        query_k: int,
        query_radius: float,
        patch_window: list[int],
        patch_k: int,
        patch_radius: float,
        wrap: bool,
    ) -> None:
        super().__init__()
        self.query_window, self.query_k, self.query_radius = tuple(query_window), query_k, query_radius
        self.patch_window, self.patch_k, self.patch_radius = tuple(patch_window), patch_k, patch_radius
        self.wrap = wrap
        self.mlp1 = shared_mlp(10 + channels1 + channels2, [hidden, dim, dim])
        self.pos1 = nn.Linear(10, dim)  # FC_pi
        self.mlp2 = shared_mlp(2 * dim, [hidden, dim])
        self.pos2 = nn.Linear(10, dim)  # FC_pc
        self.mlp3 = shared_mlp(dim + channels1 + dim, [hidden, dim])

    def _group(
        self, xyz1: torch.Tensor, xyz2: torch.Tensor, window: tuple[int, int], k: int, radius: float, nearest: bool
    ) -> Neighbours:
        """Neighbours in ``xyz2`` (B, H, W, 3) of every ``xyz1`` pixel, window centred on the same pixel."""
        H, W = xyz1.shape[1:3]
        return group_window(
            xyz1,
            xyz2,
            strided_centres(H, 1, xyz1.device),
            strided_centres(W, 1, xyz1.device),
            window,
            k,
            radius,
            nearest=nearest,
            wrap=self.wrap,
            randomise=self.training,
        )

    def forward(
        self, xyz1: torch.Tensor, feat1: torch.Tensor, xyz2: torch.Tensor, feat2: torch.Tensor
    ) -> torch.Tensor:
        """xyz1/xyz2 (B, H, W, 3), feat1 (B, H, W, C1), feat2 (B, H, W, C2) -> E (B, H, W, D)."""
        B, H, W, _ = xyz1.shape
        N = H * W
        p = xyz1.reshape(B, N, 3)
        f1 = feat1.reshape(B, N, -1)
        # stage 1: point-to-point, nearest K_q frame-2 points around the same pixel
        nb = self._group(xyz1, xyz2, self.query_window, self.query_k, self.query_radius, nearest=True)
        eu = relative_encoding(p, gather_neighbours(xyz2, nb.index))  # (B, N, Kq, 10)
        K = nb.index.shape[-1]
        h = self.mlp1(torch.cat([eu, f1.unsqueeze(2).expand(B, N, K, f1.shape[-1]), gather_neighbours(feat2, nb.index)], -1))
        w = masked_softmax(self.mlp2(torch.cat([self.pos1(eu), h], -1)), nb.mask.unsqueeze(-1), dim=2)
        e = (w * h).sum(2)  # (B, N, D)
        # stage 2: patch-to-patch, random K frame-1 neighbours
        nb = self._group(xyz1, xyz1, self.patch_window, self.patch_k, self.patch_radius, nearest=False)
        eu = relative_encoding(p, gather_neighbours(xyz1, nb.index))  # (B, N, K, 10)
        K = nb.index.shape[-1]
        e_k = gather_neighbours(e, nb.index)  # (B, N, K, D)
        x = torch.cat([self.pos2(eu), f1.unsqueeze(2).expand(B, N, K, f1.shape[-1]), e_k], -1)
        x = x * nb.mask.unsqueeze(-1)  # the reference masks the input of MLP3
        w = masked_softmax(self.mlp3(x), nb.mask.unsqueeze(-1), dim=2)
        return (w * e_k).sum(2).reshape(B, H, W, -1)
