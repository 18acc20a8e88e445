"""Attentive cost volume (Section III-C; EfficientLO-Net / PWCLO-Net: IRMVLab/EfficientLO-Net, IRMVLab/PWCLO-Net).

Frame 1 is the current frame (warped and re-projected during refinement), frame 2 the previous
one. Both are on the same level grid, except where frame 2 is a ``target_stride`` times finer
grid (``model.fine_cost_target: input``): frame-1 pixel (h, w) then searches frame 2 around pixel
(h * s_H, w * s_W).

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
        target_stride: tuple[int, int] | list[int] = (1, 1),
        correspondences: bool = False,
    ) -> None:
        super().__init__()
        self.target_stride = tuple(target_stride)
        self.query_window, self.query_k, self.query_radius = tuple(query_window), query_k, query_radius
        self.patch_window, self.patch_k, self.patch_radius = tuple(patch_window), patch_k, patch_radius
        self.wrap = wrap
        self.mlp1 = shared_mlp(10 + channels1 + channels2, [hidden, dim, dim])
        self.pos1 = nn.Linear(10, dim)  # FC_pi
        self.mlp2 = shared_mlp(2 * dim, [hidden, dim])
        self.pos2 = nn.Linear(10, dim)  # FC_pc
        self.mlp3 = shared_mlp(dim + channels1 + dim, [hidden, dim])
        self.match_logit = nn.Linear(dim, 1) if correspondences else None  # soft correspondences (match)

    def _group(
        self,
        xyz1: torch.Tensor,
        xyz2: torch.Tensor,
        window: tuple[int, int],
        k: int,
        radius: float,
        nearest: bool,
        stride: tuple[int, int] = (1, 1),
    ) -> Neighbours:
        """Neighbours in ``xyz2`` (B, H * s_H, W * s_W, 3) of every ``xyz1`` (B, H, W, 3) pixel,
        the window centred on pixel (h * s_H, w * s_W)."""
        H, W = xyz1.shape[1:3]
        return group_window(
            xyz1,
            xyz2,
            strided_centres(H, stride[0]),
            strided_centres(W, stride[1]),
            window,
            k,
            radius,
            nearest=nearest,
            wrap=self.wrap,
            randomise=self.training,
        )

    def _point_to_point(
        self, xyz1: torch.Tensor, feat1: torch.Tensor, xyz2: torch.Tensor, feat2: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, Neighbours, torch.Tensor]:
        """Stage 1 up to ``h``: h (B, N, Kq, D), Eu (B, N, Kq, 10), the frame-2 neighbours and their
        xyz (B, N, Kq, 3)."""
        B = xyz1.shape[0]
        p = xyz1.reshape(B, -1, 3)
        f1 = feat1.reshape(B, p.shape[1], -1)
        nb = self._group(
            xyz1, xyz2, self.query_window, self.query_k, self.query_radius, nearest=True, stride=self.target_stride
        )
        q = gather_neighbours(xyz2, nb.index)  # (B, N, Kq, 3)
        eu = relative_encoding(p, q)  # (B, N, Kq, 10)
        f2 = feat2.reshape(B, -1, feat2.shape[-1])  # (B, N2, C2)
        h = self.mlp1.grouped(eu, [(f1, None), (f2, nb.index)], nb.mask)  # MLP1([Eu_ij, f1_i, f2_j])
        return h, eu, nb, q

    def _attend(self, h: torch.Tensor, eu: torch.Tensor, nb: Neighbours) -> torch.Tensor:
        """The rest of stage 1: e (B, N, D) = sum_j softmax_j(MLP2([FC(Eu_ij), h_ij])) h_ij."""
        logits = self.mlp2.grouped([eu, h], [], nb.mask, through=self.pos1)  # MLP2([FC(Eu_ij), h_ij])
        w = masked_softmax(logits, nb.mask.unsqueeze(-1), dim=2)
        return (w * h).sum(2)

    def _patch_to_patch(self, xyz1: torch.Tensor, feat1: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Stage 2: E (B, H, W, D) from the stage-1 embedding e (B, N, D) of random frame-1 neighbours."""
        B, H, W, _ = xyz1.shape
        p = xyz1.reshape(B, H * W, 3)
        f1 = feat1.reshape(B, H * W, -1)
        nb = self._group(xyz1, xyz1, self.patch_window, self.patch_k, self.patch_radius, nearest=False)
        eu = relative_encoding(p, gather_neighbours(xyz1, nb.index))  # (B, N, K, 10)
        # MLP3([FC(Eu_ik), f1_i, e_k]) on the valid slots (the reference masks the input of MLP3)
        logits = self.mlp3.grouped(eu, [(f1, None), (e, nb.index)], nb.mask, through=self.pos2)
        w = masked_softmax(logits, nb.mask.unsqueeze(-1), dim=2)
        return (w * gather_neighbours(e, nb.index)).sum(2).reshape(B, H, W, -1)

    def forward(self, xyz1: torch.Tensor, feat1: torch.Tensor, xyz2: torch.Tensor, feat2: torch.Tensor) -> torch.Tensor:
        """xyz1 (B, H, W, 3), feat1 (B, H, W, C1), xyz2 (B, H2, W2, 3), feat2 (B, H2, W2, C2)
        -> E (B, H, W, D); (H2, W2) is (H, W) times ``target_stride`` (rounded up)."""
        h, eu, nb, _ = self._point_to_point(xyz1, feat1, xyz2, feat2)
        return self._patch_to_patch(xyz1, feat1, self._attend(h, eu, nb))

    def match(
        self, xyz1: torch.Tensor, feat1: torch.Tensor, xyz2: torch.Tensor, feat2: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """As :meth:`forward`, and the soft correspondence of every frame-1 point
        (``model.pose_solver: procrustes``, :mod:`dvlo4d.model.pose_solver`):
        ``y_i = sum_j softmax_j(FC(h_ij)) q_j`` over its valid stage-1 neighbours.
        Returns E (B, H, W, D), y (B, N, 3) and matched (B, N) bool (a neighbour was found)."""
        h, eu, nb, q = self._point_to_point(xyz1, feat1, xyz2, feat2)
        y, matched = self._soft_correspondence(h, nb, q)
        return self._patch_to_patch(xyz1, feat1, self._attend(h, eu, nb)), y, matched

    def rematch(
        self, xyz1: torch.Tensor, feat1: torch.Tensor, xyz2: torch.Tensor, feat2: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The soft correspondences of :meth:`match` only (stage 1, no embedding): y (B, N, 3),
        matched (B, N) for frame-1 points xyz1 (B, H, W, 3) moved off their pixels by a small step."""
        h, _, nb, q = self._point_to_point(xyz1, feat1, xyz2, feat2)
        return self._soft_correspondence(h, nb, q)

    def _soft_correspondence(
        self, h: torch.Tensor, nb: Neighbours, q: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``sum_j softmax_j(FC(h_ij)) q_j`` (B, N, 3) and whether point i has a neighbour (B, N)."""
        if self.match_logit is None:
            raise RuntimeError("this cost volume was built without correspondences=True")
        a = masked_softmax(self.match_logit(h), nb.mask.unsqueeze(-1), dim=2)  # (B, N, Kq, 1)
        return (a * q).sum(2), nb.mask.any(-1)
