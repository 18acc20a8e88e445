"""Geometry conventions: quaternions, SE(3), trajectories and the KITTI camera/LiDAR frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dvlo4d import geometry as G
from dvlo4d.data.kitti import read_poses
from tests.helpers.paths import KITTI_TR_04_10

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
vecs = arrays(np.float64, (3,), elements=st.floats(-50, 50, allow_nan=False, width=64))


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Independent rotation matrix from axis-angle."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@settings(max_examples=200, deadline=None)
@given(quats)
def test_quaternion_matrix_round_trip(q):
    qn = q / np.linalg.norm(q)
    R = G.quat_to_matrix(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    q2 = G.matrix_to_quat(R)
    assert q2[0] >= 0
    expected = G.quat_canonical(qn)
    # at w == 0 the canonical sign is ambiguous: q and -q both have w >= 0
    assert np.allclose(q2, expected, atol=1e-9) or (abs(expected[0]) < 1e-9 and np.allclose(q2, -expected, atol=1e-9))
    assert np.allclose(G.quat_to_matrix(q2), R, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(vecs.filter(lambda a: np.linalg.norm(a) > 1e-3), st.floats(0.0, np.pi, width=64))
def test_matrix_to_quat_matches_axis_angle(axis, angle):
    R = rodrigues(axis, angle)
    q = G.matrix_to_quat(R)
    k = axis / np.linalg.norm(axis)
    expected = G.quat_canonical(np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * k]))
    # near 180 degrees q and -q coincide up to the sign of w ~ 0
    assert np.allclose(q, expected, atol=1e-7) or np.allclose(q, -expected, atol=1e-7)
    assert np.isclose(G.quat_angle(q), angle, atol=1e-7)
    assert np.isclose(G.rotation_angle(R), angle, atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(quats, quats, vecs)
def test_product_matches_matrix_product_and_rotation(a, b, v):
    Ra, Rb = G.quat_to_matrix(a), G.quat_to_matrix(b)
    ab = G.quat_multiply(G.quat_normalize(a), G.quat_normalize(b))
    assert np.allclose(G.quat_to_matrix(ab), Ra @ Rb, atol=1e-10)
    assert np.allclose(G.quat_rotate(a, v), Ra @ v, atol=1e-9)
    # q (x) q^-1 = identity for any non-zero q
    assert np.allclose(G.quat_multiply(a, G.quat_inverse(a)), [1, 0, 0, 0], atol=1e-12)
    assert np.allclose(G.quat_conjugate(a), a * [1, -1, -1, -1])


def test_batched_torch_and_numpy_agree_and_keep_dtype():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 7, 4))
    t = rng.normal(size=(5, 7, 3))
    T_np = G.qt_to_matrix(q, t)
    T_th = G.qt_to_matrix(torch.from_numpy(q), torch.from_numpy(t))
    assert isinstance(T_np, np.ndarray) and T_np.shape == (5, 7, 4, 4) and T_np.dtype == np.float64
    assert isinstance(T_th, torch.Tensor) and T_th.dtype == torch.float64
    assert np.allclose(T_np, T_th.numpy())
    q2, t2 = G.matrix_to_qt(T_np)
    assert np.allclose(G.quat_to_matrix(q2), T_np[..., :3, :3], atol=1e-12) and np.allclose(t2, t)
    assert G.qt_to_matrix(torch.randn(2, 4, dtype=torch.float32), torch.randn(2, 3)).dtype == torch.float32


def test_se3_inverse_compose_transform_points():
    rng = np.random.default_rng(1)
    T = G.qt_to_matrix(rng.normal(size=(6, 4)), rng.normal(size=(6, 3)))
    assert np.allclose(G.se3_compose(T, G.se3_inverse(T)), np.eye(4), atol=1e-12)
    assert np.allclose(G.se3_inverse(T), np.linalg.inv(T), atol=1e-12)
    p = rng.normal(size=(6, 10, 3))
    hom = np.concatenate([p, np.ones((6, 10, 1))], -1)
    expected = np.einsum("bij,bnj->bni", T, hom)[..., :3]
    assert np.allclose(G.transform_points(T, p), expected)


def test_qt_compose_is_the_matrix_product():
    rng = np.random.default_rng(2)
    dq, q = rng.normal(size=(2, 8, 4))
    dt, t = rng.normal(size=(2, 8, 3))
    q_l, t_l = G.qt_compose(dq, dt, q, t)
    assert np.allclose(G.qt_to_matrix(q_l, t_l), G.qt_to_matrix(dq, dt) @ G.qt_to_matrix(q, t), atol=1e-10)


def test_rotation_and_composition_are_differentiable():
    q = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    v = torch.randn(3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(G.quat_rotate, (q, v))
    assert torch.autograd.gradcheck(G.quat_to_matrix, (q,))
    dq = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: G.qt_compose(a, v, b, v)[1], (dq, q))


def test_canonical_sign():
    q = np.array([[-0.5, 0.5, 0.5, 0.5], [0.5, -0.5, 0.5, 0.5]])
    out = G.quat_canonical(q)
    assert np.all(out[:, 0] >= 0)
    assert np.allclose(G.quat_to_matrix(out), G.quat_to_matrix(q))


def test_relative_and_accumulate_are_inverse():
    rng = np.random.default_rng(3)
    rel = G.qt_to_matrix(rng.normal(size=(20, 4)), rng.normal(size=(20, 3)))
    traj = G.accumulate_poses(rel)
    assert traj.shape == (21, 4, 4) and np.allclose(traj[0], np.eye(4))
    assert np.allclose(G.relative_poses(traj), rel, atol=1e-10)
    # batched trajectories (B, N, 4, 4)
    both = np.stack([traj, traj[::-1]])
    assert G.relative_poses(both).shape == (2, 20, 4, 4)


def test_kitti_09_ground_truth_round_trip(kitti_fixture):
    """Real KITTI poses -> LiDAR-frame relative poses -> accumulated -> cam0 again."""
    C = read_poses(kitti_fixture / "poses" / "09.txt")
    assert C.shape == (1591, 4, 4)
    T_rel = G.kitti_relative_lidar_poses(C, KITTI_TR_04_10)
    assert T_rel.shape == (1590, 4, 4)
    # LiDAR frame: x forward, so the car moves mostly along +x between frames
    assert np.median(T_rel[:, 0, 3]) > 0.5 and np.median(np.abs(T_rel[:, 1, 3])) < 0.1
    # the file's first pose is identity only to ~4e-10, which over 500 m of path is ~2e-7:
    # start the accumulation at the file's own first pose
    P = G.accumulate_poses(T_rel, G.cam_to_lidar(C[0], KITTI_TR_04_10))
    C_back = G.lidar_to_cam(P, KITTI_TR_04_10)
    assert np.abs(C_back - C).max() < 1e-9


def test_cam_lidar_conversion_matches_explicit_products():
    Tr = KITTI_TR_04_10
    rng = np.random.default_rng(4)
    C = G.qt_to_matrix(rng.normal(size=(4, 4)), rng.normal(size=(4, 3)))
    assert np.allclose(G.cam_to_lidar(C, Tr), np.linalg.inv(Tr) @ C @ Tr, atol=1e-12)
    assert np.allclose(G.lidar_to_cam(C, Tr[:3]), Tr @ C @ np.linalg.inv(Tr), atol=1e-12)
    rel = G.kitti_relative_lidar_poses(C, Tr)
    for i in range(1, 4):
        assert np.allclose(rel[i - 1], np.linalg.inv(Tr) @ np.linalg.inv(C[i - 1]) @ C[i] @ Tr, atol=1e-10)


@pytest.mark.parametrize("bad", [np.zeros(4)])
def test_normalize_guards_zero(bad):
    assert np.all(np.isfinite(G.quat_normalize(bad)))
