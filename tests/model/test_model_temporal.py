"""Memory banks (sliding windows, resets) and the Temporal Interaction and Update modules."""

from __future__ import annotations

from dataclasses import replace

import torch

from dvlo4d.model.memory import MemoryFeatureBank, MemoryPoseBank, MemoryState
from dvlo4d.model.temporal import TemporalInteraction, TemporalUpdate


def test_bank_starts_empty_and_drops_the_oldest_entry():
    bank = MemoryFeatureBank.empty(2, 3, 4)
    assert torch.equal(bank.values, torch.zeros(2, 3, 4)) and not bank.valid.any()
    for i in range(5):
        bank = bank.push(torch.full((2, 4), float(i)))
        n = min(i + 1, 3)
        assert bank.valid.sum(1).tolist() == [n, n]
        assert bank.valid[:, 3 - n :].all()  # valid entries are the newest, right-aligned
    assert bank.values[0, :, 0].tolist() == [2.0, 3.0, 4.0]  # oldest first, 0 and 1 dropped


def test_reset_empties_only_the_selected_batch_elements():
    mem = MemoryState.empty(3, 4, 5)
    for _ in range(2):
        mem = mem.push(torch.randn(3, 5), torch.randn(3, 4), torch.randn(3, 3))
    before_f, before_p, before_valid = mem.features.values.clone(), mem.poses.values.clone(), mem.valid.clone()
    out = mem.reset(torch.tensor([False, True, False]))
    assert out.valid.sum(1).tolist() == [2, 0, 2]
    assert torch.equal(out.features.values[1], torch.zeros(4, 5)) and torch.equal(
        out.poses.values[1], torch.zeros(4, 7)
    )
    assert torch.equal(out.features.values[0], before_f[0]) and torch.equal(out.features.values[2], before_f[2])
    # pure, like push and detach: the state it was called on is unchanged
    assert torch.equal(mem.valid, before_valid) and torch.equal(mem.features.values, before_f)
    assert torch.equal(mem.poses.values, before_p)
    assert not out.reset(torch.ones(3, dtype=torch.bool)).valid.any()


def test_push_and_detach_keep_content_and_cut_the_graph():
    e = torch.randn(2, 5, requires_grad=True)
    q, t = torch.randn(2, 4), torch.randn(2, 3)
    mem = MemoryState.empty(2, 3, 5).push(e, q, t)
    assert mem.features.values.requires_grad
    d = mem.detach()
    assert not d.features.values.requires_grad
    assert torch.equal(d.poses.q[:, -1], q) and torch.equal(d.poses.t[:, -1], t)
    assert torch.equal(d.features.values[:, -1], e.detach())
    assert (d.batch_size, d.history_len) == (2, 3)
    assert isinstance(d.poses, MemoryPoseBank) and isinstance(d.features, MemoryFeatureBank)


def _filled(mem: MemoryState, n: int, seed: int = 0) -> MemoryState:
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        mem = mem.push(
            torch.randn(mem.batch_size, 8, generator=g),
            torch.randn(mem.batch_size, 4, generator=g),
            torch.randn(mem.batch_size, 3, generator=g),
        )
    return mem


def test_tiu_ignores_the_content_of_empty_slots_and_is_finite_when_empty():
    torch.manual_seed(0)
    inter = TemporalInteraction(feature_dim=8, dim=16, heads=4, hidden=32, history_len=5).eval()
    update = TemporalUpdate(dim=16, hidden=32).eval()
    e = torch.randn(2, 8, requires_grad=True)
    empty = MemoryState.empty(2, 5, 8)
    q_enc, t_enc = inter.encode_history(empty)
    q, t = inter(e, empty, q_enc, t_enc)
    q_re, t_re = update(q, t, q_enc, t_enc)
    (q.sum() + t.sum() + q_re.sum() + t_re.sum()).backward()
    assert torch.isfinite(e.grad).all() and torch.isfinite(q).all() and torch.isfinite(t_re).all()
    assert torch.allclose(q.norm(dim=-1), torch.ones(2)) and torch.allclose(q_re.norm(dim=-1), torch.ones(2))
    # two valid frames; garbage written into the empty slots must not matter
    mem = _filled(empty, 2)
    garbage = MemoryState(
        MemoryFeatureBank(
            torch.where(mem.valid[..., None], mem.features.values, torch.randn(2, 5, 8) * 100), mem.valid
        ),
        MemoryPoseBank(torch.where(mem.valid[..., None], mem.poses.values, torch.randn(2, 5, 7) * 100), mem.valid),
    )
    with torch.no_grad():
        a = inter(e, mem, *inter.encode_history(mem))
        b = inter(e, garbage, *inter.encode_history(garbage))
        c = inter(e, empty, q_enc, t_enc)
    assert torch.allclose(a[0], b[0], atol=1e-6) and torch.allclose(a[1], b[1], atol=1e-6)
    assert not torch.allclose(a[1], c[1])  # the history is used


def test_residual_update_passes_the_finest_pose_through_and_composes_like_matrices():
    from dvlo4d.geometry import qt_to_matrix

    torch.manual_seed(0)
    q0 = torch.nn.functional.normalize(torch.randn(3, 4), dim=-1)
    t0, q_enc, t_enc = torch.randn(3, 3), torch.randn(3, 16), torch.randn(3, 16)
    residual = TemporalUpdate(dim=16, hidden=32, mode="residual", identity_init=True)
    q, t = residual(q0, t0, q_enc, t_enc)
    assert torch.allclose(qt_to_matrix(q, t), qt_to_matrix(q0, t0), atol=1e-6)  # untrained: (q^0, t^0) itself
    direct = TemporalUpdate(dim=16, hidden=32, mode="direct", identity_init=True)
    qd, td = direct(q0, t0, q_enc, t_enc)  # untrained, Eq. 6-7 as written: the identity, whatever q^0
    assert torch.allclose(qd, torch.tensor([1.0, 0, 0, 0]).expand(3, 4)) and torch.equal(td, torch.zeros(3, 3))
    with torch.no_grad():  # a trained-looking correction: the result is [dq|dt] @ [q0|t0]
        for layer in (residual.head_q[-1], residual.head_t[-1]):
            layer.weight.normal_(0, 0.05)
            layer.bias.add_(torch.randn_like(layer.bias) * 0.1)
        q, t = residual(q0, t0, q_enc, t_enc)
        direct.load_state_dict(residual.state_dict())
        dq, dt = direct(q0, t0, q_enc, t_enc)  # the same MLPs read directly = the correction
    expect = qt_to_matrix(dq, dt) @ qt_to_matrix(q0, t0)
    assert torch.allclose(qt_to_matrix(q, t), expect, atol=1e-5)
    assert not torch.allclose(expect, qt_to_matrix(q0, t0), atol=1e-3)


def test_temporal_update_passes_the_finest_pose_through_without_history():
    """A trained-like update (random weights, not the identity init) changes the finest pose when
    the MPB holds poses, and leaves it exactly as it is, per sequence of the batch, when the MPB
    is empty: an identical pair at the start of a sequence keeps the levels' zero motion."""
    from tests.helpers.network import filled_memory, perturb_zero_initialised, tiny_network

    net, args = tiny_network(pose_solver="point_to_plane", solver_iterations=2)
    perturb_zero_initialised(net)
    with torch.no_grad():
        for p in net.update.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(3)))
    net.eval()
    empty = net.init_memory(2)
    mixed = filled_memory(net, 2, 3).reset(torch.tensor([True, False]))  # sequence 0 starts anew
    with torch.no_grad():
        alone = net(*args, empty)
        same = net(args[0], replace(args[1], grid=args[0].grid), empty)  # the previous scan twice
        half = net(*args, mixed)
    assert torch.equal(alone.q_re, alone.q[-1]) and torch.equal(alone.t_re, alone.t[-1])
    assert torch.equal(same.q_re, same.q[-1]) and torch.equal(same.t_re, same.t[-1])
    assert torch.equal(half.q_re[0], half.q[-1][0])
    assert (half.q_re[1] - half.q[-1][1]).abs().max() > 1e-4  # with history the update acts


def test_anchored_update_cancels_what_the_mlps_add_to_every_pose_alike():
    """tiu_update=anchored: a bias of the update's output layers, which "residual" adds to every
    pose as a constant turn and shift, cancels; the input-dependent part stays."""
    from dvlo4d.geometry import quat_angle

    torch.manual_seed(0)
    update = TemporalUpdate(dim=16, hidden=32, mode="anchored")
    residual = TemporalUpdate(dim=16, hidden=32, mode="residual")
    residual.load_state_dict(update.state_dict())
    g = torch.Generator().manual_seed(1)
    q0 = torch.nn.functional.normalize(
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]) + 0.01 * torch.randn(4, 4, generator=g), dim=-1
    )
    t0 = torch.randn(4, 3, generator=g)
    q_enc, t_enc = torch.randn(4, 16, generator=g), torch.randn(4, 16, generator=g)
    identity = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(4, 4)
    with torch.no_grad():
        q, t = update(identity, torch.zeros(4, 3), q_enc, t_enc)
        assert torch.allclose(q, identity, atol=1e-6) and torch.allclose(t, torch.zeros(4, 3), atol=1e-6)
        qr, tr = residual(identity, torch.zeros(4, 3), q_enc, t_enc)
        assert quat_angle(qr).min() > 1e-3 and tr.norm(dim=-1).min() > 1e-3  # residual: a turn from nowhere
        q, t = update(q0, t0, q_enc, t_enc)
        assert (q - q0).abs().max() > 1e-5 and (t - t0).abs().max() > 1e-5  # the pose-dependent part acts
