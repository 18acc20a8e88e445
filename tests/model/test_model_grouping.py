"""Window grouping on the grid against independent brute-force references."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from dvlo4d.model.grouping import coarse_centres, gather_neighbours, group_window, strided_centres, window_offsets
from dvlo4d.model.layers import masked_max, masked_softmax


def _scan(B: int, H: int, W: int, empty: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(B, H, W, 3, generator=g) * 3.0
    xyz[torch.rand(B, H, W, generator=g) < empty] = 0.0
    return xyz


def _window_candidates(query, support, rows, cols, window, radius, wrap):
    """Python loops: for every (b, query) the set of valid support pixels in its window."""
    B, Hq, Wq, _ = query.shape
    Hs, Ws = support.shape[1:3]
    kh, kw = window
    out = {}
    for b, i, j in itertools.product(range(B), range(Hq), range(Wq)):
        p = query[b, i, j]
        cand = {}
        if p.abs().sum() > 0:
            for di in range(-(kh // 2), kh // 2 + 1):
                for dj in range(-(kw // 2), kw // 2 + 1):
                    r, c = int(rows[i]) + di, int(cols[j]) + dj
                    if not 0 <= r < Hs:
                        continue
                    if wrap:
                        c %= Ws
                    elif not 0 <= c < Ws:
                        continue
                    s = support[b, r, c]
                    d = float((s - p).norm())
                    if s.abs().sum() > 0 and d <= radius:
                        cand[r * Ws + c] = d
        out[b, i * Wq + j] = cand
    return out


CASES = [
    # (query stride, window, k, radius, wrap)
    ((1, 1), (3, 5), 4, 2.5, True),
    ((1, 1), (5, 7), 40, 100.0, False),
    ((2, 3), (3, 5), 6, 4.0, True),
    ((2, 2), (5, 3), 3, 3.0, False),
]


@pytest.mark.parametrize("nearest", [True, False])
@pytest.mark.parametrize("stride,window,k,radius,wrap", CASES)
def test_grouping_matches_brute_force_window_reference(nearest, stride, window, k, radius, wrap):
    support = _scan(2, 7, 11, empty=0.3, seed=1)
    query = support[:, :: stride[0], :: stride[1]]
    rows = strided_centres(query.shape[1], stride[0])
    cols = strided_centres(query.shape[2], stride[1])
    nb = group_window(query, support, rows, cols, window, k, radius, nearest=nearest, wrap=wrap)
    ref = _window_candidates(query, support, rows, cols, window, radius, wrap)
    assert nb.index.shape == nb.mask.shape == (2, query.shape[1] * query.shape[2], k)
    for (b, n), cand in ref.items():
        got = nb.index[b, n][nb.mask[b, n]].tolist()
        assert len(got) == len(set(got)) == min(k, len(cand))
        assert set(got) <= set(cand)  # only valid pixels inside window and radius
        if nearest:  # the k smallest distances of the window's candidates
            assert sorted(cand[i] for i in got) == pytest.approx(sorted(cand.values())[:k])


def test_nearest_equals_cdist_topk_restricted_to_the_window():
    """Against torch.cdist + topk over ALL support points, masked to the same window."""
    B, H, W, window, k = 1, 8, 20, (3, 7), 5
    xyz = _scan(B, H, W, empty=0.2, seed=3)
    nb = group_window(xyz, xyz, strided_centres(H, 1), strided_centres(W, 1), window, k, 1e9, nearest=True, wrap=True)
    pts = xyz.reshape(B, H * W, 3)
    dist = torch.cdist(pts, pts, compute_mode="donot_use_mm_for_euclid_dist")  # (B, N, N)
    r = torch.arange(H).repeat_interleave(W)
    c = torch.arange(W).repeat(H)
    dr = (r[None, :] - r[:, None]).abs()
    dc = (c[None, :] - c[:, None]) % W
    dc = torch.minimum(dc, W - dc)
    in_window = (dr <= window[0] // 2) & (dc <= window[1] // 2)
    ok = in_window & (pts != 0).any(-1)[:, None, :] & (pts != 0).any(-1)[:, :, None]
    ref = torch.where(ok, dist, torch.full_like(dist, float("inf"))).topk(k, largest=False).values
    got = torch.where(nb.mask, (gather_neighbours(xyz, nb.index) - pts[:, :, None]).norm(dim=-1), torch.inf)
    assert torch.allclose(got.sort(-1).values, ref, atol=1e-5)


def test_wrap_around_in_azimuth():
    xyz = torch.zeros(1, 1, 10, 3)
    xyz[0, 0, 0] = torch.tensor([1.0, 0.0, 0.0])
    xyz[0, 0, 9] = torch.tensor([1.0, 0.1, 0.0])
    q = xyz[:, :, :1]
    for wrap, expected in [(True, {0, 9}), (False, {0})]:
        nb = group_window(q, xyz, torch.tensor([0]), torch.tensor([0]), (1, 3), 3, 1.0, nearest=True, wrap=wrap)
        assert set(nb.index[0, 0][nb.mask[0, 0]].tolist()) == expected


def test_empty_query_has_no_neighbours_and_k_beyond_window_is_masked():
    xyz = _scan(1, 4, 6, empty=0.0, seed=5)
    xyz[0, 1, 2] = 0.0
    nb = group_window(xyz, xyz, strided_centres(4, 1), strided_centres(6, 1), (3, 3), 20, 1e9, nearest=False, wrap=True)
    assert nb.index.shape[-1] == 20
    assert not nb.mask[0, 1 * 6 + 2].any()
    assert nb.mask.sum(-1).max() <= 9 - 0  # never more than the window holds


def test_eval_order_is_fixed_and_training_order_is_random():
    xyz = _scan(2, 6, 12, empty=0.1, seed=7)
    args = (xyz, xyz, strided_centres(6, 1), strided_centres(12, 1), (5, 7), 4, 1e9)
    a = group_window(*args, nearest=False, wrap=True, randomise=False)
    b = group_window(*args, nearest=False, wrap=True, randomise=False)
    assert torch.equal(a.index, b.index) and torch.equal(a.mask, b.mask)
    torch.manual_seed(0)
    c = group_window(*args, nearest=False, wrap=True, randomise=True)
    d = group_window(*args, nearest=False, wrap=True, randomise=True)
    assert not torch.equal(c.index, d.index)


def test_centres_and_offsets():
    assert strided_centres(4, 3).tolist() == [0, 3, 6, 9]
    assert coarse_centres(5, 2).tolist() == [0, 0, 1, 1, 2]
    dh, dw = window_offsets((3, 5))
    assert dh.tolist() == [-1] * 5 + [0] * 5 + [1] * 5
    assert dw.tolist() == [-2, -1, 0, 1, 2] * 3


def test_masked_reductions_never_give_nan():
    x = torch.randn(2, 3, 4, 5, requires_grad=True)
    mask = torch.zeros(2, 3, 4, dtype=torch.bool)
    mask[0, 0, 1] = True
    s = masked_softmax(x, mask.unsqueeze(-1), dim=2)
    m = masked_max(x, mask, dim=2)
    assert torch.isfinite(s).all() and torch.isfinite(m).all()
    assert torch.equal(s[1], torch.zeros_like(s[1])) and torch.equal(m[1], torch.zeros_like(m[1]))
    assert torch.allclose(s[0, 0, 1], torch.ones(5)) and torch.equal(m[0, 0], x[0, 0, 1])
    (s.sum() + m.sum()).backward()
    assert torch.isfinite(x.grad).all()
    ref = np.exp(x[0, 0].detach().numpy()) / np.exp(x[0, 0].detach().numpy()).sum(0)
    full = masked_softmax(x[0, 0], torch.ones(4, 1, dtype=torch.bool), dim=0)
    assert np.allclose(full.detach().numpy(), ref, atol=1e-6)
