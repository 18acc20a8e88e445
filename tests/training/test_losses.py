"""Eq. 8-10 against a direct, loop-based computation."""

from __future__ import annotations

import math

import numpy as np
import torch

from dvlo4d.geometry import qt_to_matrix
from dvlo4d.training.losses import PoseLoss, collective_average_loss, frame_loss


def direct_level_loss(q_gt, t_gt, q, t, k_t, k_q):
    """Eq. 8 written out with loops over the batch and components."""
    B = len(q)
    et = sum(math.sqrt((t[b][c] - t_gt[b][c]) ** 2 + 1e-10) for b in range(B) for c in range(3)) / (3 * B)
    eq = 0.0
    for b in range(B):
        n = math.sqrt(sum(v * v for v in q[b]))
        eq += math.sqrt(sum((q_gt[b][c] - q[b][c] / n) ** 2 for c in range(4)) + 1e-10)
    eq /= B
    return et * math.exp(-k_t) + k_t + eq * math.exp(-k_q) + k_q


def test_collective_average_loss_matches_direct_computation():
    rng = np.random.default_rng(0)
    B, L, T_s = 3, 4, 3
    alpha, beta = [1.6, 0.8, 0.4, 0.2], 0.8
    loss_fn = PoseLoss(0.3, -2.0)
    k_t, k_q = loss_fn.k_t.item(), loss_fn.k_q.item()  # float32 parameters
    frames, expected = [], 0.0
    for _ in range(T_s):
        q_gt = rng.normal(size=(B, 4)) * 0.05 + [1, 0, 0, 0]
        q_gt /= np.linalg.norm(q_gt, axis=1, keepdims=True)
        t_gt = rng.normal(size=(B, 3))
        rel = qt_to_matrix(torch.tensor(q_gt), torch.tensor(t_gt))
        qs = [rng.normal(size=(B, 4)) * 0.1 + [1, 0, 0, 0] for _ in range(L)]
        ts = [rng.normal(size=(B, 3)) for _ in range(L)]
        q_re, t_re = rng.normal(size=(B, 4)) + [2, 0, 0, 0], rng.normal(size=(B, 3))
        f = frame_loss(
            loss_fn,
            rel,
            [torch.tensor(q) for q in qs],
            [torch.tensor(t) for t in ts],
            torch.tensor(q_re),
            torch.tensor(t_re),
            alpha,
            beta,
        )
        frames.append(f)
        per_frame = sum(a * direct_level_loss(q_gt, t_gt, q, t, k_t, k_q) for a, q, t in zip(alpha, qs, ts))
        per_frame += beta * direct_level_loss(q_gt, t_gt, q_re, t_re, k_t, k_q)
        expected += per_frame / T_s
        assert math.isclose(
            f.levels[2].item(), direct_level_loss(q_gt, t_gt, qs[2], ts[2], k_t, k_q), rel_tol=1e-6
        )  # exp(-k) is float32
    assert math.isclose(collective_average_loss(frames).item(), expected, rel_tol=1e-6)  # exp(-k) is float32


def test_k_t_k_q_are_learnable_and_initialised_from_the_paper():
    """Eq. 8's gradients in closed form: dL/dk_t = 1 - e_t exp(-k_t), dL/dk_q = 1 - e_q exp(-k_q),
    dL/dt = exp(-k_t) sign(t - t_gt) / (3B) for the element-wise L1 term."""
    loss_fn = PoseLoss()
    assert loss_fn.k_t.item() == 0.0 and loss_fn.k_q.item() == -2.5
    rel = torch.eye(4).expand(2, 4, 4)
    q = torch.tensor([[0.9, 0.1, 0.0, 0.0]] * 2, requires_grad=True)
    t = torch.tensor([[0.5, -0.25, 0.0]] * 2, requires_grad=True)
    alpha = 0.7
    f = frame_loss(loss_fn, rel, [q], [t], None, None, [alpha], 0.8)
    assert f.refined is None
    f.total.backward()
    e_t = (0.5 + 0.25 + math.sqrt(1e-10)) / 3  # per-component smoothed L1, batch mean
    n = math.hypot(0.9, 0.1)
    e_q = math.sqrt((1 - 0.9 / n) ** 2 + (0.1 / n) ** 2 + 1e-10)  # identity target (1, 0, 0, 0)
    assert math.isclose(loss_fn.k_t.grad.item(), alpha * (1 - e_t * math.exp(0.0)), rel_tol=1e-5)
    assert math.isclose(loss_fn.k_q.grad.item(), alpha * (1 - e_q * math.exp(2.5)), rel_tol=1e-5)
    expected_t_grad = alpha * math.exp(0.0) / 6 * torch.tensor([[1.0, -1.0, 0.0]] * 2)  # d sqrt(x^2+eps)/dx at 0 is 0
    assert torch.allclose(t.grad, expected_t_grad, atol=1e-6)


def test_perfect_prediction_leaves_only_the_k_terms():
    loss_fn = PoseLoss()
    rel = qt_to_matrix(torch.tensor([[0.99, 0.0, 0.1, 0.0]]), torch.tensor([[1.0, 0.2, 0.0]]))
    from dvlo4d.training.losses import pose_targets

    q, t = pose_targets(rel)
    value = loss_fn(q, t, q, t).item()
    # e_t = sqrt(1e-10) = 1e-5 per component, e_q = 1e-5
    assert math.isclose(value, 1e-5 + 0.0 + 1e-5 * math.exp(2.5) - 2.5, rel_tol=1e-6)
