"""Small networks and inputs: the tiny config's network on two box-street scans with KITTI's
calibration, its memory filled, zero-initialised layers perturbed; a ring scan and a refinement
level's up-sampler."""

from __future__ import annotations

import math

import numpy as np
import torch

from dvlo4d.config import load_config
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.network import DVLO4D
from dvlo4d.model.refinement import EmbeddingUpsampler
from tests.helpers.paths import KITTI_TR_04_10
from tests.helpers.tiny_runs import TINY

P2 = np.array([[707.0912, 0.0, 601.8873, 46.88783], [0.0, 707.0912, 183.1104, 0.1178601], [0.0, 0.0, 1.0, 0.006203223]])


def street_inputs(B: int, H: int, W: int, h: int, w: int, seed: int = 0) -> tuple[FrameInputs, FrameInputs]:
    """The previous and the current frame of a box-shaped street (walls, ground): two scans 0.8 m
    apart along x and two images, KITTI calibration."""
    g = torch.Generator().manual_seed(seed)
    el = torch.deg2rad(torch.linspace(2.0, -24.8, H))
    az = math.pi - (torch.arange(W) + 0.5) * 2 * math.pi / W

    def scan(shift: float) -> torch.Tensor:
        d = torch.stack([el.cos()[:, None] * az.cos(), el.cos()[:, None] * az.sin(), el.sin()[:, None].expand(H, W)], 0)
        r_wall = 7.0 / d[1].abs().clamp_min(1e-3)  # walls at y = +-7 m
        r_ground = 1.73 / (-d[2]).clamp_min(1e-3)  # ground 1.73 m below
        r = torch.minimum(torch.minimum(r_wall, r_ground), torch.full_like(r_wall, 25.0))
        r = r + 0.05 * torch.rand(B, H, W, generator=g)
        xyz = d[None] * r[:, None] + torch.tensor([shift, 0.0, 0.0]).view(1, 3, 1, 1)
        drop = (torch.rand(B, 1, H, W, generator=g) < 0.15).expand(B, 3, H, W)
        return torch.where(drop, torch.zeros_like(xyz), xyz)

    l2i = torch.tensor(P2 @ KITTI_TR_04_10, dtype=torch.float32)
    scale = torch.tensor([[w / 1296, 0, 0], [0, h / 384, 0], [0, 0, 1.0]])  # shrink the camera for small images
    l2i = (scale @ l2i).expand(B, 1, 3, 4).contiguous()
    size = torch.tensor([min(h, 370), min(w, 1226)]).expand(B, 1, 2).contiguous()
    imgs = [torch.randn(B, 1, 3, h, w, generator=g) for _ in range(2)]
    return FrameInputs(scan(0.0), imgs[0], l2i, size), FrameInputs(scan(-0.8), imgs[1], l2i, size)


def tiny_network(**override) -> tuple[DVLO4D, tuple[FrameInputs, FrameInputs]]:
    """The tiny config's network (``model.*`` overrides) and :func:`street_inputs` for it: ``net(*pair, memory)``."""
    cfg = load_config(TINY, [f"model.{k}={v}" for k, v in override.items()])
    torch.manual_seed(0)
    return DVLO4D(cfg.model), street_inputs(2, 16, 256, 64, 192)


def filled_memory(net: DVLO4D, B: int, n: int):
    g = torch.Generator().manual_seed(1)
    mem = net.init_memory(B)
    for _ in range(n):
        q = torch.nn.functional.normalize(torch.randn(B, 4, generator=g), dim=-1)
        mem = mem.push(torch.randn(B, net.cfg.cost_dim, generator=g), q, torch.randn(B, 3, generator=g))
    return mem


def perturb_zero_initialised(net: DVLO4D) -> None:
    """Deformable-DETR zero inits (offsets, weights, query projection) block gradients to the
    position embedding at step 0; give them small values so every path is exercised."""
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for p in net.parameters():
            if p.dim() > 1 and (p == 0).all():
                p.copy_(torch.randn(p.shape, generator=g) * 0.01)


def ring_scan(H: int, W: int, B: int = 1, seed: int = 0) -> torch.Tensor:
    """(B, H, W, 3) one point at every pixel centre of a 64-beam-like scan, ranges 8-20 m."""
    g = torch.Generator().manual_seed(seed)
    el = torch.deg2rad(torch.linspace(2.0, -24.8, H))
    az = math.pi - (torch.arange(W) + 0.5) * 2 * math.pi / W
    r = 8 + 12 * torch.rand(B, H, W, generator=g)
    x = r * el.cos()[:, None] * az.cos()
    y = r * el.cos()[:, None] * az.sin()
    z = r * el.sin()[:, None]
    return torch.stack([x, y, z], -1)


def embedding_upsampler(C: int = 6, D: int = 8) -> EmbeddingUpsampler:
    return EmbeddingUpsampler(
        dense_channels=C, coarse_channels=D, dim=D, hidden=16, stride=[1, 2], window=[3, 5], k=4, radius=6.0, wrap=True
    )
