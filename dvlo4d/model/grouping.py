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


def _axis_map(centres: torch.Tensor) -> tuple[int, int] | None:
    """``(step, repeat)`` when query pixel i of an axis centres on support pixel
    ``(i * step) // repeat`` (a strided or a coarse-to-dense axis), else None."""
    c = centres.tolist()
    n = len(c)
    if n == 0 or c[0] != 0:
        return None
    if n == 1:
        return 1, 1
    if c[1] > 0:
        step, repeat = c[1], 1
    else:
        repeat = next((i for i, v in enumerate(c) if v != 0), n)
        step = 1
    return (step, repeat) if c == [(i * step) // repeat for i in range(n)] else None


def _padded_support(support_xyz: torch.Tensor, window: tuple[int, int], wrap: bool) -> torch.Tensor:
    """(B, 3, Hs + kH - 1, Ws + kW - 1): the support grid channel first, padded so that window slot
    (i, j) of support pixel (h, w) is padded pixel (h + i, w + j); rows outside the grid, columns
    outside it (no ``wrap``) and empty pixels hold +inf, so they are never within a radius."""
    kh, kw = window
    far = torch.where(valid_points(support_xyz).unsqueeze(-1), support_xyz, torch.full_like(support_xyz, torch.inf))
    x = far.permute(0, 3, 1, 2)  # (B, 3, Hs, Ws)
    left, right = kw // 2, kw - 1 - kw // 2
    if wrap:  # columns wrap around the cylinder (any window width, as the modulo of the reference)
        x = x.index_select(3, torch.arange(-left, x.shape[3] + right, device=x.device) % x.shape[3])
    else:
        x = torch.nn.functional.pad(x, (left, right), value=torch.inf)
    return torch.nn.functional.pad(x, (0, 0, kh // 2, kh - 1 - kh // 2), value=torch.inf)


def _window_distances(
    query_xyz: torch.Tensor,
    support_xyz: torch.Tensor,
    centre_rows: torch.Tensor,
    centre_cols: torch.Tensor,
    window: tuple[int, int],
    wrap: bool,
) -> torch.Tensor:
    """Squared distance (B, Hq * Wq, kH * kW) from every query to every slot of its window (row-major
    slots, +inf for empty or outside slots), ``dx^2 + dy^2 + dz^2`` in that order.

    Strided and coarse-to-dense axes read the windows as a strided view of the padded grid
    (``unfold``: no (B, N, P, 3) copy of the candidates); other centres gather the windows."""
    B, Hq, Wq, _ = query_xyz.shape
    kh, kw = window
    padded = _padded_support(support_xyz, (kh, kw), wrap)  # (B, 3, Hp, Wp)
    query = query_xyz.permute(0, 3, 1, 2)  # (B, 3, Hq, Wq)
    rows, cols = _axis_map(centre_rows), _axis_map(centre_cols)
    win = None
    if rows is not None and cols is not None:
        (sh, rh), (sw, rw) = rows, cols
        hc, wc = -(-Hq // rh), -(-Wq // rw)  # window centres per axis
        win = padded.unfold(2, kh, sh).unfold(3, kw, sw)[:, :, :hc, :wc]  # (B, 3, hc, wc, kH, kW) view
        if win.shape[2] == hc and win.shape[3] == wc:
            query = torch.nn.functional.pad(query, (0, wc * rw - Wq, 0, hc * rh - Hq)).reshape(B, 3, hc, rh, wc, rw)
            win = win[:, :, :, None, :, None]  # (B, 3, hc, 1, wc, 1, kH, kW)
        else:  # centres past the grid's end: gathered below
            win = None
    if win is None:  # any other centres: gather each query's window
        device = padded.device
        win = padded.unfold(2, kh, 1).unfold(3, kw, 1)  # (B, 3, Hs, Ws, kH, kW) view
        win = win[:, :, centre_rows.to(device)[:, None], centre_cols.to(device)[None, :]]  # (B, 3, Hq, Wq, kH, kW)
        win, query, rh, rw = win[:, :, :, None, :, None], query[:, :, :, None, :, None], 1, 1
    d2 = torch.sub(win[:, 0], query[:, 0, ..., None, None]).square_()  # (B, hc, rh, wc, rw, kH, kW)
    d = torch.empty_like(d2)  # one buffer for the other two coordinates: no fresh pages per pass
    for c in (1, 2):
        d2.add_(torch.sub(win[:, c], query[:, c, ..., None, None], out=d).square_())
    d2 = d2.reshape(B, d2.shape[1] * rh, d2.shape[3] * rw, kh * kw)
    return d2[:, :Hq, :Wq].reshape(B, Hq * Wq, kh * kw)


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
            (:func:`strided_centres` / :func:`coarse_centres` on the CPU read the windows as a view.)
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
    window = tuple(window)
    P = window[0] * window[1]
    d2 = _window_distances(query_xyz, support_xyz, centre_rows, centre_cols, window, wrap)  # (B, Nq, P)
    r2 = min(radius * radius, torch.finfo(d2.dtype).max)  # an infinite radius still excludes empty slots (+inf)
    valid = (d2 <= r2) & valid_points(query_xyz).reshape(B, Hq * Wq, 1)  # (B, Nq, P)
    if nearest:
        key = d2.masked_fill(~valid, torch.inf)
    else:  # first valid slots in scan order: rank by position in it, invalid ones after all valid
        order = scan_order(P, randomise, device)  # slot order[r] is scanned r-th
        rank = torch.empty_like(order).scatter_(0, order, torch.arange(P, device=device)).to(d2.dtype)
        key = torch.where(valid, rank, rank + P)
    k_eff = min(k, P)
    slot = key.topk(k_eff, dim=-1, largest=False, sorted=True).indices  # (B, Nq, k_eff)
    dh, dw = window_offsets(window, device)  # (P,)
    rows = centre_rows.to(device).repeat_interleave(Wq).view(1, -1, 1) + dh[slot]  # (B, Nq, k_eff)
    cols = centre_cols.to(device).repeat(Hq).view(1, -1, 1) + dw[slot]
    if wrap:
        cols = cols % Ws
    index = rows.clamp(0, Hs - 1) * Ws + cols.clamp(0, Ws - 1)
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
