"""Warp, re-projection, composition and the refinement step."""

from __future__ import annotations

import math

import torch

from dvlo4d.geometry import qt_to_matrix, quat_normalize, transform_points
from dvlo4d.model.cost_volume import AttentiveCostVolume
from dvlo4d.model.refinement import LevelState, PoseHead, RefinementLevel, level_fov, warp_and_reproject, warp_points
from dvlo4d.projection import project_to_grid
from tests.helpers.network import embedding_upsampler, ring_scan


def _pose(yaw_deg: float = 3.0, t=(0.8, 0.1, 0.02)) -> tuple[torch.Tensor, torch.Tensor]:
    a = math.radians(yaw_deg) / 2
    return torch.tensor([[math.cos(a), 0.0, 0.0, math.sin(a)]]), torch.tensor([t])


def test_warp_and_reproject_equals_transform_then_projection():
    xyz = ring_scan(16, 225)
    xyz[0, 3, 10:20] = 0.0
    feats = torch.randn(1, 16, 225, 5)
    q, t = _pose()
    fov = (2.0, -24.8)
    grid, f = warp_and_reproject(xyz, feats, q, t, fov)
    T = qt_to_matrix(q, t)  # (1, 4, 4)
    pts = transform_points(T, xyz.reshape(1, -1, 3))
    pts = torch.where((xyz.reshape(1, -1, 3) != 0).any(-1, keepdim=True), pts, torch.zeros_like(pts))
    ref_grid, ref_f = project_to_grid(pts, 16, 225, *fov, features=feats.reshape(1, -1, 5))
    assert torch.allclose(grid, ref_grid, atol=1e-5) and torch.allclose(f, ref_f, atol=1e-6)
    assert (warp_points(xyz, q, t)[0, 3, 10:20] == 0).all()  # empty pixels stay empty


def test_level_fov_keeps_strided_rows_in_their_rows():
    """Re-projecting the un-warped strided points onto the level grid keeps every row."""
    H, W = 64, 1800
    scan = ring_scan(H, W)
    for row_stride, (sh, sw) in [(4, (4, 8)), (8, (8, 16)), (16, (16, 32))]:
        strided = scan[:, ::sh, ::sw]
        Hl, Wl = strided.shape[1:3]
        fov = level_fov(2.0, -24.8, H, row_stride, Hl)
        grid, _ = project_to_grid(strided.reshape(1, -1, 3), Hl, Wl, *fov)
        assert torch.allclose(grid, strided), row_stride


def _refinement_level(C: int = 6, D: int = 8) -> RefinementLevel:
    cv = AttentiveCostVolume(
        channels1=C,
        channels2=C,
        dim=D,
        hidden=16,
        query_window=[3, 7],
        query_k=4,
        query_radius=100.0,
        patch_window=[3, 5],
        patch_k=4,
        patch_radius=2.0,
        wrap=True,
    )
    return RefinementLevel(
        channels=C,
        dim=D,
        hidden=16,
        cost_volume=cv,
        up_embedding=embedding_upsampler(C, D),
        up_mask=embedding_upsampler(C, D),
        head=PoseHead(dim=D, hidden=32, dropout=0.5),
    )


def _level_inputs(C: int = 6, D: int = 8):
    torch.manual_seed(0)
    xyz1 = ring_scan(4, 32, B=2, seed=1)
    xyz2 = ring_scan(4, 32, B=2, seed=2)
    f1, f2 = torch.randn(2, 4, 32, C), torch.randn(2, 4, 32, C)
    coarse_xyz = xyz1[:, :, ::2]
    coarse = LevelState(
        coarse_xyz,
        torch.randn(2, 4, 16, D),
        torch.randn(2, 4, 16, D),
        quat_normalize(torch.randn(2, 4)),
        torch.randn(2, 3) * 0.1,
    )
    q = quat_normalize(torch.tensor([[1.0, 0.01, -0.02, 0.03], [1.0, 0.0, 0.0, -0.05]]))
    t = torch.tensor([[0.5, 0.0, 0.1], [1.0, -0.2, 0.0]])
    return (xyz1, f1), (xyz2, f2), coarse, q, t


def test_refinement_with_identity_residual_leaves_the_pose_unchanged():
    level = _refinement_level().eval()
    with torch.no_grad():  # the head outputs exactly the identity residual
        level.head.fc_q.weight.zero_()
        level.head.fc_q.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
        level.head.fc_t.weight.zero_()
        level.head.fc_t.bias.zero_()
    frame1, frame2, coarse, q, t = _level_inputs()
    q_l, t_l, state = level(frame1, frame2, coarse, q, t, (2.0, -24.8))
    assert torch.allclose(q_l, q, atol=1e-6) and torch.allclose(t_l, t, atol=1e-6)
    assert torch.allclose(state.pending_q, torch.tensor([[1.0, 0, 0, 0]]).expand(2, 4))


def test_refinement_composes_the_residual_like_matrices():
    """q^l = dq q^{l+1}, [0, t^l] = dq [0, t^{l+1}] dq^-1 + [0, dt] (Section III-C): with the head
    set to emit a known residual, the level's pose is that residual's matrix times the input's."""
    level = _refinement_level().eval()
    dq = quat_normalize(torch.tensor([[0.98, 0.05, -0.1, 0.15]]))  # ~20 deg: order matters
    dt = torch.tensor([[0.3, -0.2, 0.05]])
    with torch.no_grad():  # constant head output: zero weights, the residual as bias
        level.head.fc_q.weight.zero_()
        level.head.fc_q.bias.copy_(dq[0] * 2.0)  # unnormalised on purpose: the head normalises
        level.head.fc_t.weight.zero_()
        level.head.fc_t.bias.copy_(dt[0])
    frame1, frame2, coarse, q, t = _level_inputs()
    with torch.no_grad():
        q_l, t_l, state = level(frame1, frame2, coarse, q, t, (2.0, -24.8))
    expected = qt_to_matrix(dq, dt) @ qt_to_matrix(q, t)  # (2, 4, 4): residual applied after
    got = qt_to_matrix(q_l, t_l)
    assert torch.allclose(got, expected, atol=1e-5)
    assert not torch.allclose(got, qt_to_matrix(q, t) @ qt_to_matrix(dq, dt), atol=1e-3)  # not the other order
    assert torch.allclose(q_l.norm(dim=-1), torch.ones(2), atol=1e-6)
    # the state hands the residual (what the finer level's up-sampling still has to apply)
    assert torch.allclose(state.pending_q, dq.expand(2, 4), atol=1e-6)
    assert torch.allclose(state.pending_t, dt.expand(2, 3), atol=1e-6)


def test_upsampler_output_is_zero_at_empty_pixels():
    up = embedding_upsampler().eval()
    (xyz1, f1), _, coarse, _, _ = _level_inputs()
    xyz1 = xyz1.clone()
    xyz1[:, 1, 5:9] = 0.0
    out = up(xyz1, f1, coarse.xyz, coarse.embedding)
    assert out.shape == (2, 4, 32, 8)
    assert (out[:, 1, 5:9] == 0).all() and (out[:, 0].abs().sum(-1) > 0).all()
