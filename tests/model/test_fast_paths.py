"""The fast paths compute what the plain ones did: window grouping read as a strided view of the
grid, masked MLPs run on the valid rows only, and outside training their BatchNorms folded into
the Linears. The plain code paths are kept here as
reference functions (not in the package); fixed inputs go through both and every output, every
gradient and every BatchNorm statistic is compared. Each comparison is also shown to notice a
path that computes something else (a neighbour from the wrong index, a dropped row)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from dvlo4d.model import grouping, layers, point_to_plane
from dvlo4d.model.grouping import (
    Neighbours,
    coarse_centres,
    group_window,
    scan_order,
    strided_centres,
    valid_points,
    window_offsets,
)
from dvlo4d.model.layers import ChannelLastBatchNorm, MaskedSequential, make_mlp, masked_max, shared_mlp
from dvlo4d.model.point_to_plane import PlaneTarget, projective_match
from dvlo4d.projection import cylindrical_pixels
from tests.helpers.network import tiny_network


@torch.no_grad()
def _reference_group_window(
    query_xyz, support_xyz, centre_rows, centre_cols, window, k, radius, nearest, wrap, randomise=False
) -> Neighbours:
    """The plain window grouping: every query gathers its (P, 3) window of candidates."""
    B, Hq, Wq, _ = query_xyz.shape
    Hs, Ws = support_xyz.shape[1:3]
    dh, dw = window_offsets(window)
    P = dh.numel()
    if not nearest:
        order = scan_order(P, randomise)
        dh, dw = dh[order], dw[order]
    rows = centre_rows[:, None, None] + dh  # (Hq, 1, P)
    cols = centre_cols[None, :, None] + dw  # (1, Wq, P)
    inside = (rows >= 0) & (rows < Hs)
    if wrap:
        cols = cols % Ws
    else:
        inside = inside & (cols >= 0) & (cols < Ws)
    flat = rows.clamp(0, Hs - 1) * Ws + cols.clamp(0, Ws - 1)
    Nq = Hq * Wq
    flat = flat.expand(Hq, Wq, P).reshape(Nq, P)
    inside = inside.expand(Hq, Wq, P).reshape(Nq, P)
    candidates = support_xyz.reshape(B, Hs * Ws, 3)[:, flat]  # (B, Nq, P, 3)
    d2 = (candidates - query_xyz.reshape(B, Nq, 1, 3)).square().sum(-1)
    support_ok = valid_points(support_xyz).reshape(B, Hs * Ws)[:, flat]
    query_ok = valid_points(query_xyz).reshape(B, Nq, 1)
    valid = inside & support_ok & query_ok & (d2 <= radius * radius)
    if nearest:
        key = torch.where(valid, d2, torch.full_like(d2, float("inf")))
    else:
        position = torch.arange(P, dtype=d2.dtype)
        key = torch.where(valid, position, position + P)
    k_eff = min(k, P)
    slot = key.topk(k_eff, dim=-1, largest=False, sorted=True).indices
    index = flat.expand(B, Nq, P).gather(-1, slot)
    mask = valid.gather(-1, slot)
    if k_eff < k:
        index = torch.nn.functional.pad(index, (0, k - k_eff))
        mask = torch.nn.functional.pad(mask, (0, k - k_eff), value=False)
    return Neighbours(index, mask)


def _reference_masked_sequential(self: MaskedSequential, x: torch.Tensor, valid: torch.Tensor | None = None):
    """The plain masked MLP: every row runs, each BatchNorm masks its statistics; the invalid rows
    of the output are zeroed at the end (the contract the max over slots relies on, tested below
    against the masked max)."""
    for layer in self:
        x = layer(x, valid) if isinstance(layer, ChannelLastBatchNorm) else layer(x)
    return x if valid is None else torch.where(valid.unsqueeze(-1), x, torch.zeros_like(x))


def _reference_grouped(self: MaskedSequential, slots, tables, valid, *, through=None):
    """The plain neighbour MLP: the concatenated input, every row."""
    B, N, K = valid.shape
    slots = [slots] if isinstance(slots, torch.Tensor) else list(slots)
    parts = [through(slots[0]) if through is not None else slots[0], *slots[1:]]
    for table, index in tables:
        if index is None:
            parts.append(table.unsqueeze(2).expand(B, N, K, table.shape[-1]))
        else:
            parts.append(torch.stack([t[i] for t, i in zip(table, index)]))  # (B, N, K, C)
    return _reference_masked_sequential(self, torch.cat(parts, -1), valid)


def _scan(B: int, H: int, W: int, seed: int, empty: float = 0.25) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(B, H, W, 3, generator=g) * 2.0
    xyz[torch.rand(B, H, W, generator=g) < empty] = 0.0
    return xyz


# (name, support (H, W), query of it: ("stride", sh, sw) | ("coarse", H, W, sh, sw) | ("any", rows, cols), window)
CASES = [
    ("same grid", (9, 31), ("stride", 1, 1), (5, 11)),
    ("strided", (9, 31), ("stride", 2, 3), (3, 5)),
    ("strided, even window", (8, 30), ("stride", 2, 4), (4, 6)),
    ("coarse to dense", (5, 16), ("coarse", 9, 31, 2, 2), (3, 7)),
    ("window wider than the grid", (3, 7), ("stride", 1, 1), (5, 9)),
    ("any centres", (6, 10), ("any", [0, 3, 5, 2], [9, 0, 0, 4, 1]), (3, 5)),
]


def _case(support_hw, query, seed):
    support = _scan(2, *support_hw, seed)
    if query[0] == "stride":
        _, sh, sw = query
        q = support[:, ::sh, ::sw] + 0.2 * torch.randn(
            support[:, ::sh, ::sw].shape, generator=torch.Generator().manual_seed(seed)
        )
        q = torch.where(valid_points(support[:, ::sh, ::sw]).unsqueeze(-1), q, torch.zeros_like(q))
        return q, support, strided_centres(q.shape[1], sh), strided_centres(q.shape[2], sw)
    if query[0] == "coarse":
        _, H, W, sh, sw = query
        q = _scan(2, H, W, seed + 100)
        return q, support, coarse_centres(H, sh), coarse_centres(W, sw)
    _, rows, cols = query
    q = _scan(2, len(rows), len(cols), seed + 200)
    return q, support, torch.tensor(rows), torch.tensor(cols)


@pytest.mark.parametrize("name,support_hw,query,window", CASES, ids=[c[0] for c in CASES])
def test_window_grouping_equals_the_gathered_reference(name, support_hw, query, window):
    q, support, rows, cols = _case(support_hw, query, seed=len(name))
    for nearest in (True, False):
        for wrap in (True, False):
            for randomise in (False, True):
                for k, radius in ((4, 2.5), (100, float("inf"))):  # k beyond the window, no radius limit
                    args = (q, support, rows, cols, window, k, radius, nearest, wrap, randomise)
                    torch.manual_seed(7)
                    expected = _reference_group_window(*args)
                    torch.manual_seed(7)
                    got = group_window(*args)
                    assert torch.equal(got.index, expected.index), (nearest, wrap, randomise, k)
                    assert torch.equal(got.mask, expected.mask), (nearest, wrap, randomise, k)
                    assert got.mask.any()


def test_the_grouping_comparison_notices_a_neighbour_from_the_wrong_index():
    q, support, rows, cols = _case((9, 31), ("stride", 1, 1), seed=3)
    args = (q, support, rows, cols, (5, 11), 4, 2.5, True, True)
    shifted = _reference_group_window(q, support, rows, (cols + 1) % 31, *args[4:])  # windows one column off
    got = group_window(*args)
    assert not torch.equal(got.index, shifted.index)
    off_by_one = got.index.clone()
    off_by_one[0, 5, 0] += 1
    assert not torch.equal(off_by_one, _reference_group_window(*args).index)


def _masked_mlp_case(seed: int):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 30, 6, 5, generator=g) * 2 + 1  # (B, N, K, C)
    valid = torch.rand(2, 30, 6, generator=g) < 0.7
    x = torch.where(valid.unsqueeze(-1), x, torch.full_like(x, 1e3))  # invalid slots hold junk
    return x, valid


def _run_masked_mlp(mlp: MaskedSequential, x, valid, forward):
    """Output, input gradient, parameter gradients and running statistics through ``forward``."""
    x = x.clone().requires_grad_(True)
    mlp.zero_grad(set_to_none=True)
    y = forward(mlp, x, valid)
    pooled = masked_max(y, valid, dim=-2)  # (B, N, C): how every reader consumes the output
    (pooled.square().sum() + pooled.sum()).backward()
    grads = [p.grad.clone() for p in mlp.parameters()]
    stats = [b.clone() for b in mlp.buffers()]
    return y.detach(), x.grad[valid], grads, stats, pooled.detach()


def test_masked_mlp_on_valid_rows_equals_the_whole_tensor_with_masked_statistics():
    x, valid = _masked_mlp_case(0)
    torch.manual_seed(0)
    mlp = shared_mlp(5, [16, 8]).train()
    state = {k: v.clone() for k, v in mlp.state_dict().items()}
    y_ref, gx_ref, g_ref, s_ref, p_ref = _run_masked_mlp(mlp, x, valid, _reference_masked_sequential)
    mlp.load_state_dict(state)
    y, gx, g, s, p = _run_masked_mlp(mlp, x, valid, MaskedSequential.forward)
    assert torch.allclose(y[valid], y_ref[valid], atol=1e-5)
    assert (y[~valid] == 0).all()  # nothing runs on an invalid slot
    assert torch.allclose(p, p_ref, atol=1e-5) and torch.allclose(gx, gx_ref, atol=1e-5)
    for a, b in zip(g, g_ref):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)
    for a, b in zip(s, s_ref):
        assert torch.equal(a, b) if a.dtype == torch.long else torch.allclose(a, b, atol=1e-6)
    mlp.eval()  # running statistics: the valid rows are the same, with or without the mask
    assert torch.allclose(mlp(x, valid)[valid], _reference_masked_sequential(mlp, x, valid)[valid], atol=1e-5)


def test_the_max_over_all_slots_of_a_relu_mlp_with_zeroed_invalid_slots_is_the_masked_max():
    """Set convs and up-samplers pool with a plain max: their MLPs end in ReLU and leave zeros at
    invalid slots, so the max over all K slots equals the masked max, gradients included (a dead
    unit's 0 may tie with an invalid slot's 0; ReLU passes no gradient at 0 either way)."""
    x, valid = _masked_mlp_case(3)
    valid[0, :2] = False  # queries with no neighbour
    torch.manual_seed(0)
    mlp = shared_mlp(5, [8, 6]).double().train()
    results = []
    for pool in (lambda h: h.amax(dim=-2), lambda h: masked_max(h, valid, dim=-2)):
        mlp.zero_grad(set_to_none=True)
        xi = x.double().requires_grad_(True)
        out = pool(mlp(xi, valid))
        (out * torch.arange(6, dtype=out.dtype)).sum().backward()
        results.append((out.detach(), [p.grad.clone() for p in mlp.parameters()], xi.grad[valid]))
    (a, ga, xa), (b, gb, xb) = results
    assert torch.equal(a, b) and (a[0, :2] == 0).all() and (a == 0).any()
    assert all(torch.allclose(u, v, atol=1e-12) for u, v in zip(ga, gb)) and torch.allclose(xa, xb, atol=1e-12)


def test_the_masked_mlp_comparison_notices_a_dropped_row():
    x, valid = _masked_mlp_case(1)
    torch.manual_seed(0)
    mlp = shared_mlp(5, [16, 8]).train()
    expected = _reference_masked_sequential(mlp, x, valid)
    dropped = valid.clone()
    dropped[0, 0, dropped[0, 0].nonzero()[0]] = False  # one valid slot left out of the statistics
    assert not torch.allclose(mlp(x, dropped)[valid & dropped], expected[valid & dropped], atol=1e-5)


def test_grouped_mlp_equals_the_concatenated_input_with_gradients():
    """Slots through a folded Linear, a second slot part, a narrow query table (gathered into the
    slot input) and a wide neighbour table (projected, then gathered)."""
    g = torch.Generator().manual_seed(4)
    B, N, K, M = 2, 12, 5, 9
    eu, extra = torch.randn(B, N, K, 10, generator=g), torch.randn(B, N, K, 3, generator=g)
    own, other = torch.randn(B, N, 6, generator=g), torch.randn(B, M, 9, generator=g)
    index = torch.randint(0, M, (B, N, K), generator=g)
    valid = torch.rand(B, N, K, generator=g) < 0.7
    torch.manual_seed(0)
    mlp, through = shared_mlp(8 + 3 + 6 + 9, [16, 4]).double().train(), torch.nn.Linear(10, 8).double()
    inputs = [t.double().requires_grad_(True) for t in (eu, extra, own, other)]
    results = []
    for fn in (MaskedSequential.grouped, _reference_grouped):
        for t in [*inputs, *mlp.parameters(), *through.parameters()]:
            t.grad = None
        out = fn(mlp, [inputs[0], inputs[1]], [(inputs[2], None), (inputs[3], index)], valid, through=through)
        masked_max(out, valid, dim=-2).square().sum().backward()
        grads = [t.grad.clone() for t in [*inputs, *mlp.parameters(), *through.parameters()]]
        results.append((out.detach()[valid], grads))
    (got, got_grads), (expected, expected_grads) = results
    assert torch.allclose(got, expected, atol=1e-12)
    for a, b in zip(got_grads, expected_grads):
        assert torch.allclose(a, b, atol=1e-11)


def test_few_valid_rows_and_synchronised_statistics_take_the_whole_tensor():
    x, valid = _masked_mlp_case(2)
    mlp = shared_mlp(5, [8]).train()
    one = torch.zeros_like(valid)
    one[0, 0, 0] = True  # a single valid row: no batch statistics of its own
    assert torch.allclose(mlp(x, one)[one], _reference_masked_sequential(mlp, x, one)[one], atol=1e-5)
    mlp[1].sync = True  # trainer.sync_batchnorm without a process group: the masked path, same numbers
    assert torch.allclose(mlp(x, valid)[valid], _reference_masked_sequential(mlp, x, valid)[valid], atol=1e-5)


def _evaluation_mlps():
    """Evaluation-mode MLPs of each layer order the network builds, with running statistics and
    affine parameters away from their initial values."""
    torch.manual_seed(5)
    mlps = {
        "shared_mlp": shared_mlp(5, [16, 8]),
        "leaky_bn": make_mlp(5, [12, 7], activation="leaky_relu", batch_norm=True),
        "plain_head": make_mlp(5, [12, 7]),
    }
    for mlp in mlps.values():
        for m in mlp:
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-1.0, 1.0)
                m.running_var.uniform_(0.2, 3.0)
                m.weight.data.uniform_(0.5, 1.5)
                m.bias.data.uniform_(-0.5, 0.5)
        mlp.double().eval()
    return mlps


@pytest.mark.parametrize("name", ["shared_mlp", "leaky_bn", "plain_head"])
def test_evaluation_mlps_with_folded_batchnorm_equal_the_layer_by_layer_path(name):
    mlp = _evaluation_mlps()[name]
    x, valid = _masked_mlp_case(6)
    x = x.double()
    assert mlp.folded() is not None and mlp.train().folded() is None
    mlp.eval()
    assert torch.allclose(mlp(x), _reference_masked_sequential(mlp, x), atol=1e-12)  # every row
    got, expected = mlp(x, valid), _reference_masked_sequential(mlp, x, valid)
    assert torch.allclose(got[valid], expected[valid], atol=1e-12) and (got[~valid] == 0).all()
    # the neighbour form: a folded first Linear, the query's own row and a gathered table
    g = torch.Generator().manual_seed(7)
    B, N, K, M = 2, 30, 6, 9
    slot = torch.randn(B, N, K, 3, generator=g, dtype=torch.float64)
    own, table = (
        torch.randn(B, N, 1, generator=g, dtype=torch.float64),
        torch.randn(B, M, 2, generator=g, dtype=torch.float64),
    )
    index = torch.randint(0, M, (B, N, K), generator=g)
    args = ([slot], [(own, None), (table, index)], valid)
    x_in = torch.nn.Linear(3, 2).double()
    got, expected = mlp.grouped(*args, through=x_in), _reference_grouped(mlp, *args, through=x_in)
    assert torch.allclose(got[valid], expected[valid], atol=1e-12)


def test_the_folding_comparison_notices_a_dropped_running_mean():
    """The running mean moves the output beyond the equivalence tolerance: a fold that forgot it
    would fail the comparison above."""
    mlp = _evaluation_mlps()["shared_mlp"]
    x, valid = _masked_mlp_case(6)
    x = x.double()
    expected = _reference_masked_sequential(mlp, x, valid)
    for m in mlp:
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.zero_()  # what a fold that forgot the mean computes
    assert not torch.allclose(MaskedSequential.forward(mlp, x, valid)[valid], expected[valid], atol=1e-6)


def _training_step(net, args):
    """A training pair and an online pair in float64 (so that the comparison sees the computation,
    not float32 rounding amplified by the Gauss-Newton solves): every pose output and every
    parameter gradient."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # the memory banks too
    try:
        net.double()
        args = tuple(
            replace(f, grid=f.grid.double(), image=f.image.double(), lidar_to_image=f.lidar_to_image.double())
            for f in args
        )
        torch.manual_seed(11)  # the same random-K draws in both runs
        net.train()
        net.zero_grad(set_to_none=True)
        out = net(*args, net.init_memory(args[0].batch_size))
        loss = sum(q.square().sum() + t.square().sum() for q, t in zip(out.q, out.t)) + out.t_re.sum()
        loss.backward()
        grads = {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}
        net.eval()
        with torch.no_grad():
            online = net(*args, net.init_memory(args[0].batch_size))
    finally:
        torch.set_default_dtype(default)
    return [*out.q, *out.t, out.q_re, out.t_re, online.q_re, online.t_re], grads


@pytest.mark.parametrize("solver", ["regression", "point_to_plane"])
def test_network_outputs_and_gradients_equal_the_reference_paths(solver, monkeypatch):
    net, args = tiny_network(pose_solver=solver)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    outs, grads = _training_step(net, args)
    with monkeypatch.context() as m:
        for module in (grouping, *_group_window_users()):
            m.setattr(module, "group_window", _reference_group_window)
        m.setattr(layers.MaskedSequential, "forward", _reference_masked_sequential)
        m.setattr(layers.MaskedSequential, "grouped", _reference_grouped)
        m.setattr(point_to_plane, "projective_match", _reference_projective_match)
        for module in _masked_softmax_users():
            m.setattr(module, "masked_softmax", _reference_masked_softmax)
        net.load_state_dict(state)
        ref_outs, ref_grads = _training_step(net, args)
    for a, b in zip(outs, ref_outs):
        assert torch.allclose(a, b, atol=1e-10), (a - b).abs().max()
    assert grads.keys() == ref_grads.keys()
    for name, g in grads.items():
        err = float((g - ref_grads[name]).norm())
        assert err <= 1e-8 * float(ref_grads[name].norm()) + 1e-12, (name, err)  # + 1e-12: gradients that are 0


def _masked_softmax_users():
    import sys

    return [m for name, m in sys.modules.items() if name.startswith("dvlo4d.model") and hasattr(m, "masked_softmax")]


def _group_window_users():
    from dvlo4d.model import cost_volume, point_encoder, refinement

    return cost_volume, point_encoder, refinement


@torch.no_grad()
def _reference_projective_match(points, target, window, gate):
    """The plain projective match: every point gathers its (P, 3) window of candidates."""
    B, N, _ = points.shape
    H, W = target.xyz.shape[1:3]
    row, col = cylindrical_pixels(points, H, W, target.fov[0], target.fov[1])
    dh, dw = window_offsets(window)
    rows = row[..., None] + dh
    flat = rows.clamp(0, H - 1) * W + (col[..., None] + dw) % W
    grid = target.xyz.reshape(B, H * W, 3)
    cand = grid.gather(1, flat.reshape(B, -1, 1).expand(-1, -1, 3)).reshape(B, N, -1, 3)
    d2 = (cand - points[:, :, None]).square().sum(-1)
    ok = (rows >= 0) & (rows < H) & valid_points(cand) & (d2 <= gate * gate)
    ok = ok & valid_points(points)[..., None]
    best = torch.where(ok, d2, torch.full_like(d2, float("inf"))).argmin(-1, keepdim=True)
    return flat.gather(-1, best)[..., 0], ok.any(-1)


def _street_pair(seed: int):
    """A grid of a street (walls, ground) and moved copies of its points, some off the grid's rows."""
    from tests.helpers.network import street_inputs

    grid = street_inputs(2, 16, 96, 8, 8, seed=seed)[0].grid.permute(0, 2, 3, 1).contiguous()  # (B, H, W, 3)
    g = torch.Generator().manual_seed(seed)
    points = grid.reshape(2, -1, 3) + 0.3 * torch.randn(2, 16 * 96, 3, generator=g)
    points[:, :40, 2] += 6.0  # far above the top row
    points[:, 40:60] = 0.0  # empty points
    return grid, points


@pytest.mark.parametrize("window,gate", [((5, 17), 1.0), ((3, 9), 0.3), ((4, 6), 100.0)])
def test_projective_match_equals_the_gathered_reference(window, gate):
    grid, points = _street_pair(seed=len(window) + int(gate))
    target = PlaneTarget(grid, (2.0, -24.8))
    index, found = projective_match(points, target, window, gate)
    expected_index, expected_found = _reference_projective_match(points, target, window, gate)
    assert torch.equal(found, expected_found) and found.any() and not found.all()
    assert torch.equal(index, expected_index)
    wrong = PlaneTarget(torch.roll(grid, 1, dims=2), (2.0, -24.8))  # the comparison notices a shifted grid
    assert not torch.equal(projective_match(points, wrong, window, gate)[0], expected_index)


def _reference_masked_softmax(logits, mask, dim):
    """The plain masked softmax: exponentials of the shifted logits, masked and normalised."""
    mask = mask.expand_as(logits)
    logits = torch.where(mask, logits, torch.full_like(logits, torch.finfo(logits.dtype).min))
    top = logits.amax(dim=dim, keepdim=True).detach()
    e = torch.exp(logits - top) * mask
    return e / e.sum(dim=dim, keepdim=True).clamp_min(torch.finfo(logits.dtype).tiny)


def test_masked_softmax_equals_the_plain_one_with_gradients_and_empty_sets():
    g = torch.Generator().manual_seed(5)
    logits = (torch.randn(3, 20, 6, 4, generator=g) * 5).double()
    mask = torch.rand(3, 20, 6, 1, generator=g) < 0.6
    mask[0, :3] = False  # empty sets
    weights = torch.randn(3, 20, 6, 4, generator=g).double()
    results = []
    for fn in (layers.masked_softmax, _reference_masked_softmax):
        x = logits.clone().requires_grad_(True)
        y = fn(x, mask, dim=2)
        (y * weights).sum().backward()
        results.append((y.detach(), x.grad))
    (y, gx), (y_ref, gx_ref) = results
    assert torch.allclose(y, y_ref, atol=1e-12) and torch.allclose(gx, gx_ref, atol=1e-12)
    assert (y[0, :3] == 0).all() and torch.isfinite(gx).all() and (gx[0, :3] == 0).all()
    assert torch.allclose(y.sum(2)[mask.any(2).expand(-1, -1, 4)], torch.ones((), dtype=y.dtype))
    shifted = _reference_masked_softmax(logits, torch.roll(mask, 1, dims=2), dim=2)  # noticed: another mask
    assert not torch.allclose(y, shifted, atol=1e-3)
