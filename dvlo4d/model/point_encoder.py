"""Hierarchical point encoder on the cylindrical grid (Section III-A, EfficientLO-Net).

Each level keeps the strided pixels of the previous level's grid as its points (projection-aware
"stride sampling" of EfficientLO-Net, IRMVLab/EfficientLO-Net) and describes each with a set conv over random-K
neighbours inside a window and a radius (its set conv). Empty pixels stay empty at every level: their
features are zeros.
"""

from __future__ import annotations

import torch
from torch import nn

from dvlo4d.model.grouping import gather_neighbours, group_window, strided_centres
from dvlo4d.model.layers import shared_mlp


class SetConv(nn.Module):
    """EfficientLO-Net set conv (``PointNetSaModule``, IRMVLab/EfficientLO-Net).

    Queries are the pixels ``(h * s_H, w * s_W)`` of the support grid; each groups K random
    neighbours in a ``window`` of the support grid within ``radius``, encodes
    ``[xyz_k - xyz_centre, f_k]`` with a shared MLP and max-pools over the valid neighbours.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        widths: list[int],
        stride: tuple[int, int] | list[int],
        window: tuple[int, int] | list[int],
        k: int,
        radius: float,
        wrap: bool,
    ) -> None:
        super().__init__()
        self.stride = tuple(stride)
        self.window = tuple(window)
        self.k = k
        self.radius = radius
        self.wrap = wrap
        self.mlp = shared_mlp(3 + in_channels, widths)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, Hs, Ws, 3), features (B, Hs, Ws, C) or None (raw scan: xyz only)
        -> query xyz (B, Hq, Wq, 3) and features (B, Hq, Wq, C_out), Hq = ceil(Hs / s_H)."""
        sh, sw = self.stride
        query = xyz[:, ::sh, ::sw]  # (B, Hq, Wq, 3)
        B, Hq, Wq, _ = query.shape
        nb = group_window(
            query,
            xyz,
            strided_centres(Hq, sh),
            strided_centres(Wq, sw),
            self.window,
            self.k,
            self.radius,
            nearest=False,
            wrap=self.wrap,
            randomise=self.training,
        )
        rel = gather_neighbours(xyz, nb.index) - query.reshape(B, Hq * Wq, 1, 3)  # (B, Nq, K, 3)
        if features is None:
            h = self.mlp(rel, nb.mask)  # (B, Nq, K, C_out); BatchNorm statistics over valid slots only
        else:  # MLP([rel, f_k]) with f_k gathered after the first layer (layers.MaskedSequential.grouped)
            h = self.mlp.grouped(rel, [(features.reshape(B, -1, features.shape[-1]), nb.index)], nb.mask)
        # the MLP ends in ReLU (>= 0) and its invalid slots are zeros (MaskedSequential), so the
        # max over all K slots is the max over the valid ones, and 0 for an empty query
        out = h.amax(dim=-2)  # (B, Nq, C_out)
        return query, out.reshape(B, Hq, Wq, -1)


class PointEncoder(nn.ModuleList):
    """The four set-conv levels (l0 finest .. l3 coarsest), shared by both frames.

    The raw scan has no features (EfficientLO-Net feeds an all-zero 3-channel tensor, which is
    the same as none). Level l+1 reads the (fused) features of level l, so the levels are
    called one at a time by :class:`dvlo4d.model.network.FrameEncoder`, interleaved with fusion.
    """

    def __init__(
        self,
        *,
        strides: list[list[int]],
        channels: list[int],
        hidden: list[list[int]],
        windows: list[list[int]],
        ks: list[int],
        radii: list[float],
        wrap: bool,
    ) -> None:
        in_ch = [0, *channels[:-1]]
        super().__init__(
            SetConv(in_channels=c_in, widths=[*h, c_out], stride=s, window=w, k=k, radius=r, wrap=wrap)
            for c_in, c_out, h, s, w, k, r in zip(in_ch, channels, hidden, strides, windows, ks, radii)
        )
