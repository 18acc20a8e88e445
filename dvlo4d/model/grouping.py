"""Projection-aware neighbour grouping on the cylindrical grid (EfficientLO-Net, IRMVLab/EfficientLO-Net).

A pure-PyTorch, vectorised form of EfficientLO-Net's ``fused_conv_random_k`` /
``fused_conv_select_k`` CUDA kernels: each query pixel looks only at a kH x kW window of the
support grid around its centre pixel, never at the whole scan. A window pixel is a candidate when
it lies inside the grid in rows (columns wrap around in azimuth when ``wrap``), is not empty
(xyz != 0), and lies within ``radius`` of the query point; an empty query gets no neighbours.

* random-K (``nearest=False``): the first K candidates in a permuted scan order of the window.
  Training draws a fresh permutation per call, shared by all queries and the batch (as the
  reference's ``randperm``); evaluation uses one fixed permutation, so it is deterministic (the
  reference is not).
* nearest-K (``nearest=True``): the K candidates closest to the query.

Slots beyond the number of candidates are masked out (the reference's ``flag_copy`` duplicates
the first hit instead; with masked reductions the result is the same).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

_EVAL_SEED = 0  # seed of the fixed window scan order used in evaluation mode


class Neighbours(NamedTuple):
    """Grouping result: ``index`` (B, Nq, K) long into the flattened support grid (Hs*Ws) and
    ``mask`` (B, Nq, K) bool, False for empty slots."""

    index: torch.Tensor
    mask: torch.Tensor


def window_offsets(
    window: tuple[int, int] | list[int], device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column offsets (P,) of a kH x kW window centred on its middle pixel, row-major."""
    kh, kw = window
    dh = torch.arange(kh, device=device) - kh // 2
    dw = torch.arange(kw, device=device) - kw // 2
    return dh.repeat_interleave(kw), dw.repeat(kh)


def strided_centres(n: int, stride: int, device: torch.device | None = None) -> torch.Tensor:
    """Support index of each query row/column when the queries are the strided support pixels."""
    return torch.arange(n, device=device) * stride


def coarse_centres(n: int, stride: int, device: torch.device | None = None) -> torch.Tensor:
    """Support index of each dense query row/column on a grid that is ``stride`` times coarser."""
    return torch.arange(n, device=device) // stride


def scan_order(size: int, randomise: bool, device: torch.device | None = None) -> torch.Tensor:
    """Permutation (P,) of the window slots: fresh from the global RNG, or fixed (evaluation)."""
    if randomise:
        return torch.randperm(size, device=device)
    gen = torch.Generator().manual_seed(_EVAL_SEED)
    return torch.randperm(size, generator=gen).to(device)


@torch.no_grad()
def group_window(
    query_xyz: torch.Tensor,
    support_xyz: torch.Tensor,
    centre_rows: torch.Tensor,
    centre_cols: torch.Tensor,
    window: tuple[int, int] | list[int],
    k: int,
    radius: float,
    nearest: bool,
    wrap: bool,
    randomise: bool = False,
) -> Neighbours:
    """K neighbours of every query pixel inside its window of the support grid.

    Args:
        query_xyz: (B, Hq, Wq, 3) query points (zeros = empty pixel).
        support_xyz: (B, Hs, Ws, 3) support points (zeros = empty pixel).
        centre_rows: (Hq,) long, support row of each query row's window centre.
        centre_cols: (Wq,) long, support column of each query column's window centre.
        window: (kH, kW) window size in support pixels.
        k: neighbours per query.
        radius: maximum Euclidean distance in metres.
        nearest: nearest-K (select_k) instead of random-K (random_k).
        wrap: columns wrap around the cylinder.
        randomise: random-K draws a new scan order (training); otherwise a fixed one.
    Returns:
        :class:`Neighbours` with (B, Hq*Wq, k) index and mask.
    """
    B, Hq, Wq, _ = query_xyz.shape
    Hs, Ws = support_xyz.shape[1:3]
    device = query_xyz.device
    dh, dw = window_offsets(window, device)  # (P,)
    P = dh.numel()
    if not nearest:
        order = scan_order(P, randomise, device)
        dh, dw = dh[order], dw[order]
    rows = centre_rows.to(device)[:, None, None] + dh  # (Hq, 1, P)
    cols = centre_cols.to(device)[None, :, None] + dw  # (1, Wq, P)
    inside = (rows >= 0) & (rows < Hs)  # (Hq, 1, P)
    if wrap:
        cols = cols % Ws
    else:
        inside = inside & (cols >= 0) & (cols < Ws)  # (Hq, Wq, P)
    flat = rows.clamp(0, Hs - 1) * Ws + cols.clamp(0, Ws - 1)  # (Hq, Wq, P)
    Nq = Hq * Wq
    flat = flat.expand(Hq, Wq, P).reshape(Nq, P)
    inside = inside.expand(Hq, Wq, P).reshape(Nq, P)

    candidates = support_xyz.reshape(B, Hs * Ws, 3)[:, flat]  # (B, Nq, P, 3)
    centre = query_xyz.reshape(B, Nq, 1, 3)
    d2 = (candidates - centre).square().sum(-1)  # (B, Nq, P)
    support_ok = valid_points(support_xyz).reshape(B, Hs * Ws)[:, flat]  # (B, Nq, P)
    query_ok = valid_points(query_xyz).reshape(B, Nq, 1)
    valid = inside & support_ok & query_ok & (d2 <= radius * radius)  # (B, Nq, P)
    if nearest:
        key = torch.where(valid, d2, torch.full_like(d2, float("inf")))
    else:  # first valid slots in scan order: rank by position, invalid ones after all valid
        position = torch.arange(P, device=device, dtype=d2.dtype)
        key = torch.where(valid, position, position + P)
    k_eff = min(k, P)
    slot = key.topk(k_eff, dim=-1, largest=False, sorted=True).indices  # (B, Nq, k_eff)
    index = flat.expand(B, Nq, P).gather(-1, slot)
    mask = valid.gather(-1, slot)
    if k_eff < k:
        pad = (0, k - k_eff)
        index = torch.nn.functional.pad(index, pad)
        mask = torch.nn.functional.pad(mask, pad, value=False)
    return Neighbours(index, mask)


def gather_neighbours(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Values of the neighbours: values (B, Hs, Ws, C) or (B, Ns, C), index (B, Nq, K)
    -> (B, Nq, K, C). Differentiable with respect to ``values``."""
    B, C = values.shape[0], values.shape[-1]
    flat = values.reshape(B, -1, C)  # (B, Ns, C)
    Nq, K = index.shape[1:]
    picked = flat.gather(1, index.reshape(B, Nq * K, 1).expand(B, Nq * K, C))
    return picked.reshape(B, Nq, K, C)


def valid_points(xyz: torch.Tensor) -> torch.Tensor:
    """(...,) bool, True where a grid pixel holds a point (xyz != 0)."""
    return (xyz != 0).any(-1)
