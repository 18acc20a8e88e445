"""The Procrustes pose solver (model.pose_solver: procrustes) and the input-grid cost target
(model.fine_cost_target: input): the Gauss-Newton step against a closed-form Kabsch, soft
correspondences, the cell features of the input grid, and the network switches."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dvlo4d.geometry import qt_compose, qt_to_matrix, quat_to_matrix, transform_points
from dvlo4d.model.cost_volume import AttentiveCostVolume
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.network import FrameEncoding
from dvlo4d.model.pose_solver import ProcrustesPoseSolver, axis_angle_to_quat, skew, weighted_point_to_point
from dvlo4d.model.refinement import PoseHead, RefinementLevel
from tests.helpers.network import (
    embedding_upsampler,
    filled_memory,
    perturb_zero_initialised,
    ring_scan,
    street_inputs,
    tiny_network,
)


def _kabsch(p: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(4, 4) the weighted least-squares rigid motion taking p (N, 3) onto y (N, 3), by SVD."""
    w = w / w.sum()
    mp, my = w @ p, w @ y
    H = ((p - mp) * w[:, None]).T @ (y - my)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    T = np.eye(4)
    T[:3, :3] = Vt.T @ D @ U.T
    T[:3, 3] = my - T[:3, :3] @ mp
    return T


def _motion(yaw: float, pitch: float, t: tuple[float, float, float]) -> torch.Tensor:
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    R = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]) @ torch.tensor(
        [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]
    )
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, torch.tensor(t)
    return T


def test_skew_and_axis_angle_agree_with_cross_product_and_rodrigues():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(5, 3, generator=g, dtype=torch.float64), torch.randn(5, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(skew(a) @ b[..., None], torch.linalg.cross(a, b)[..., None])
    w = torch.randn(5, 3, generator=g, dtype=torch.float64)
    K = skew(w / w.norm(dim=-1, keepdim=True))
    th = w.norm(dim=-1)[:, None, None]
    rodrigues = torch.eye(3, dtype=torch.float64) + th.sin() * K + (1 - th.cos()) * K @ K
    assert torch.allclose(quat_to_matrix(axis_angle_to_quat(w)), rodrigues, atol=1e-12)
    zero = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    q = axis_angle_to_quat(zero)
    assert torch.equal(q.detach(), torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64))
    q[0, 1].backward()  # d q_x / d w_x = 1/2 at the identity, finite
    assert torch.allclose(zero.grad, torch.tensor([[0.5, 0.0, 0.0]], dtype=torch.float64))


def test_gauss_newton_steps_converge_to_the_closed_form_kabsch():
    p = ring_scan(8, 64, seed=3).reshape(1, -1, 3).double()  # (1, N, 3)
    T = _motion(math.radians(2.5), math.radians(-0.7), (0.9, -0.15, 0.04))
    y = transform_points(T, p)
    w = torch.rand(1, p.shape[1], generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    w = w / w.sum()
    expected = _kabsch(p[0].numpy(), y[0].numpy(), w[0].numpy())
    assert np.allclose(expected, T.numpy(), atol=1e-9)  # exact correspondences: Kabsch is the motion
    q, t = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64)
    errors = []
    for _ in range(3):  # what three refinement levels do: solve, warp, solve again
        dq, dt = weighted_point_to_point(transform_points(qt_to_matrix(q, t), p), y, w, damping=1e-9)
        q, t = qt_compose(dq, dt, q, t)
        errors.append(np.abs(qt_to_matrix(q, t)[0].numpy() - expected).max())
    assert errors[0] < 2e-3  # one linearised step: second-order error in a 2.6 deg turn
    assert errors[1] < 1e-6 and errors[2] < 1e-9


def test_solver_iterations_compose_their_steps_into_the_closed_form_motion():
    p = ring_scan(8, 64, seed=7).reshape(1, -1, 3).double()
    T = _motion(math.radians(-2.0), math.radians(0.5), (1.1, 0.2, -0.03))
    y = transform_points(T, p)
    N, D = p.shape[1], 4
    embedding, mask = torch.randn(1, N, D, dtype=torch.float64), torch.randn(1, N, D, dtype=torch.float64)
    matched = torch.ones(1, N, dtype=torch.bool)
    calls = []

    def rematch(moved: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # exact matches: the same targets
        calls.append(moved)
        return y, matched

    errors = {}
    for iterations in (1, 3):
        solver = ProcrustesPoseSolver(dim=D, damping=1e-9, iterations=iterations).double()
        torch.manual_seed(0)
        solver.confidence.reset_parameters()
        w = torch.softmax(solver.confidence(torch.cat([embedding, mask], -1)).squeeze(-1), dim=1)
        expected = _kabsch(p[0].numpy(), y[0].numpy(), w[0].detach().numpy())
        dq, dt = solver(p, y, matched, embedding, mask, rematch)
        errors[iterations] = np.abs(qt_to_matrix(dq, dt)[0].detach().numpy() - expected).max()
    assert len(calls) == 2  # the second and third steps match again
    assert errors[1] < 3e-3 and errors[3] < 1e-8
    with pytest.raises(ValueError, match="rematch"):
        ProcrustesPoseSolver(dim=D, damping=1e-3, iterations=2).double()(p, y, matched, embedding, mask)


def test_gauss_newton_ignores_zero_weights_and_damping_bounds_a_degenerate_step():
    p = ring_scan(4, 32, seed=4).reshape(1, -1, 3).double()
    T = _motion(math.radians(1.0), 0.0, (0.5, 0.0, 0.0))
    y = transform_points(T, p)
    outliers = torch.zeros(p.shape[1], dtype=torch.bool)
    outliers[::5] = True
    y_bad = torch.where(outliers[None, :, None], y + 30.0, y)
    w = (~outliers).double()[None] / (~outliers).sum()
    clean = weighted_point_to_point(p, y, w, 1e-9)
    dirty = weighted_point_to_point(p, y_bad, w, 1e-9)
    assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(clean, dirty))
    one = torch.zeros_like(w)
    one[0, 0] = 1.0  # all weight on one point: rotation is unobservable, the damping keeps it finite
    dq, dt = weighted_point_to_point(p, y, one, 1e-3)
    assert torch.isfinite(dq).all() and torch.isfinite(dt).all() and float(dt.norm()) < 2.0


def test_soft_correspondences_with_one_candidate_are_the_nearest_point_of_the_finer_grid():
    dense = ring_scan(8, 64, B=2, seed=5)  # (B, 8, 64, 3) frame 2 at the input resolution
    sparse = dense[:, ::2, ::4]  # (B, 4, 16, 3) frame 1: the strided points, exactly on frame 2's
    cv = AttentiveCostVolume(
        channels1=4,
        channels2=4,
        dim=8,
        hidden=8,
        query_window=[3, 9],
        query_k=1,
        query_radius=100.0,
        patch_window=[3, 5],
        patch_k=4,
        patch_radius=2.0,
        wrap=True,
        target_stride=[2, 4],
        correspondences=True,
    ).eval()
    E, y, matched = cv.match(sparse, torch.randn(2, 4, 16, 4), dense, torch.randn(2, 8, 64, 4))
    assert E.shape == (2, 4, 16, 8) and matched.all()
    assert torch.equal(y, sparse.reshape(2, -1, 3))  # a point's nearest frame-2 point is itself
    shifted = sparse + torch.tensor([0.05, 0.0, 0.0])
    _, y, _ = cv.match(shifted, torch.randn(2, 4, 16, 4), dense, torch.randn(2, 8, 64, 4))
    assert torch.equal(y, sparse.reshape(2, -1, 3))  # moved a little: the same nearest point
    plain = AttentiveCostVolume(
        channels1=4,
        channels2=4,
        dim=8,
        hidden=8,
        query_window=[3, 9],
        query_k=1,
        query_radius=100.0,
        patch_window=[3, 5],
        patch_k=4,
        patch_radius=2.0,
        wrap=True,
    )
    with pytest.raises(RuntimeError, match="correspondences"):
        plain.match(sparse, torch.randn(2, 4, 16, 4), dense, torch.randn(2, 8, 64, 4))


def test_input_level_gives_every_input_pixel_the_feature_of_its_level0_cell():
    grid = ring_scan(6, 12, B=1, seed=6)
    grid[0, 1, 2] = 0.0  # an empty input pixel
    f0 = torch.arange(3 * 3 * 2, dtype=torch.float32).reshape(1, 3, 3, 2)
    enc = FrameEncoding([grid[:, ::2, ::4]], [f0], grid)
    xyz, feat = enc.input_level([2, 4])
    assert torch.equal(xyz, grid) and enc.input_rows == 6
    for r in range(6):
        for c in range(12):
            want = torch.zeros(2) if (r, c) == (1, 2) else f0[0, r // 2, c // 4]
            assert torch.equal(feat[0, r, c], want), (r, c)


def test_procrustes_levels_replace_the_refinement_heads_and_train_every_parameter():
    net, args = tiny_network(pose_solver="procrustes", fine_cost_target="input", solver_iterations=2)
    names = [n for n, _ in net.named_parameters()]
    assert not any(n.startswith("refine.") and ".head." in n for n in names)
    assert sum(n.endswith("solver.confidence.weight") for n in names) == 3
    assert net.refine[-1].cost_volume.target_stride == (2, 4)  # level 0 searches the 16 x 256 input grid
    net.train()
    perturb_zero_initialised(net)
    out = net(*args, filled_memory(net, 2, 3))
    loss = (
        sum(q.sum() * (i + 1) + t.sum() for i, (q, t) in enumerate(zip(out.q, out.t))) + out.q_re.sum() + out.t_re.sum()
    )
    loss.backward()
    # a confidence bias shifts every point's logit alike: the softmax over points cancels it, so
    # its gradient is zero up to rounding (it was ~1e-9 with other BatchNorm statistics)
    shift_invariant = {f"refine.{i}.solver.confidence.bias" for i in range(3)}
    dead = [n for n, p in net.named_parameters() if p.grad is None or not (p.grad != 0).any()]
    assert [n for n in dead if n not in shift_invariant] == []
    assert all(abs(float(dict(net.named_parameters())[n].grad.sum())) < 1e-5 for n in shift_invariant)
    paper_names = {n for n, _ in tiny_network()[0].named_parameters()}  # the default keeps the paper's network
    assert not any("solver" in n or "match_logit" in n for n in paper_names)


def test_procrustes_network_measures_the_direction_of_a_shift_before_training():
    """The inductive bias, untrained: the scans of street_inputs are 0.8 m apart along x (the current
    frame's points sit at x - 0.8), so the refined pose moves them forward, and swapping the
    frames moves them back. The magnitude falls short until the confidences learn to trust the
    few structures that carry the motion (the ground and the walls along x slide onto
    themselves), as for point-to-point ICP; the regression heads start at the identity (0)."""
    net, _ = tiny_network(pose_solver="procrustes", fine_cost_target="input", fusion="none")
    prev, cur = (FrameInputs(f.grid) for f in street_inputs(2, 16, 256, 64, 192))  # scans only
    net.eval()
    with torch.no_grad():
        ahead = net(prev, cur, net.init_memory(2)).t_re
        back = net(cur, prev, net.init_memory(2)).t_re
    assert (ahead[:, 0] > 0.08).all() and (ahead[:, 0] < 0.8).all()
    assert (back[:, 0] < -0.08).all() and (back[:, 0] > -0.8).all()
    assert (ahead[:, 1:].abs() < 0.1).all() and (back[:, 1:].abs() < 0.1).all()


def test_solver_switches_are_validated():
    with pytest.raises(ValueError, match="pose_solver"):
        tiny_network(pose_solver="svd")
    with pytest.raises(ValueError, match="fine_cost_target"):
        tiny_network(fine_cost_target="dense")
    with pytest.raises(ValueError, match="fine_cost_window"):
        tiny_network(fine_cost_window="[5]")
    with pytest.raises(ValueError, match="solver_damping"):
        tiny_network(solver_damping=0)
    with pytest.raises(ValueError, match="solver_iterations"):
        tiny_network(solver_iterations=0)
    cv = AttentiveCostVolume(
        channels1=6,
        channels2=6,
        dim=8,
        hidden=16,
        query_window=[3, 7],
        query_k=4,
        query_radius=100.0,
        patch_window=[3, 5],
        patch_k=4,
        patch_radius=2.0,
        wrap=True,
    )
    with pytest.raises(ValueError, match="a pose head or a pose solver"):
        RefinementLevel(
            channels=6,
            dim=8,
            hidden=16,
            cost_volume=cv,
            up_embedding=embedding_upsampler(),
            up_mask=embedding_upsampler(),
        )
    with pytest.raises(ValueError, match="point-to-plane solver's prior only"):
        RefinementLevel(
            channels=6,
            dim=8,
            hidden=16,
            cost_volume=cv,
            up_embedding=embedding_upsampler(),
            up_mask=embedding_upsampler(),
            head=PoseHead(dim=8, hidden=16, dropout=0.0),
            solver=ProcrustesPoseSolver(dim=8, damping=1e-3, iterations=1),
        )
