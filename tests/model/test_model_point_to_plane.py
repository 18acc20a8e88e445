"""The pose chain of the geometric refinement levels: the point-to-point step and the network
with oracle correspondences, and the point-to-plane step (model.pose_solver: point_to_plane)
against an independent least-squares solution, on planes of known motion and on kitti-preset
pairs of the synthetic world (paper-size grid), identical pairs and degenerate scans."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dvlo4d.geometry import matrix_to_quat, qt_compose, qt_to_matrix, transform_points
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.grouping import valid_points
from dvlo4d.model.point_to_plane import (
    PlaneTarget,
    geman_mcclure,
    grid_normals,
    normals_at,
    projective_match,
    register_to_planes,
    weighted_point_to_plane,
)
from dvlo4d.model.pose_solver import weighted_point_to_point
from dvlo4d.model.refinement import RefinementLevel, level_fov, warp_and_reproject
from tests.helpers.network import perturb_zero_initialised, tiny_network

FOV = (2.0, -24.8)


def _yaw_deg(T: np.ndarray) -> float:
    return math.degrees(math.atan2(T[1, 0], T[0, 0]))


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Rotation angle (deg) of inv(A) B, by atan2 in float64 (exact near zero)."""
    R = np.linalg.solve(A[:3, :3], B[:3, :3])
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return math.degrees(math.atan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(R) - 1.0)))


def _motion(yaw_deg: float, t=(0.0, 0.0, 0.0), pitch_deg: float = 0.0) -> np.ndarray:
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    T = np.eye(4)
    T[:3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    T[:3, 3] = t
    return T


def _qt(T: np.ndarray, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    return matrix_to_quat(torch.as_tensor(T[None, :3, :3], dtype=dtype)), torch.as_tensor(T[None, :3, 3], dtype=dtype)


def _box_street(H: int, W: int, seed: int = 0) -> torch.Tensor:
    """(1, H, W, 3) a street of two walls (y = +-7 m), a back wall (x = 18 m), a front wall
    (x = -15 m) and the ground (z = -1.73 m), sampled at the pixel centres of the grid."""
    g = torch.Generator().manual_seed(seed)
    el = torch.deg2rad(torch.linspace(FOV[0], FOV[1], H)).double()
    az = math.pi - (torch.arange(W).double() + 0.5) * 2 * math.pi / W
    d = torch.stack([el.cos()[:, None] * az.cos(), el.cos()[:, None] * az.sin(), el.sin()[:, None].expand(H, W)], -1)
    planes = [(d[..., 1], 7.0), (-d[..., 1], 7.0), (d[..., 0], 18.0), (-d[..., 0], 15.0), (-d[..., 2], 1.73)]
    r = torch.full((H, W), float("inf"), dtype=torch.float64)
    for cosine, dist in planes:
        r = torch.minimum(
            r, torch.where(cosine > 1e-3, dist / cosine.clamp_min(1e-3), torch.full_like(r, float("inf")))
        )
    xyz = d * r[..., None]
    xyz = xyz * (torch.rand(H, W, 1, generator=g, dtype=torch.float64) > 0.1)  # 10 % dropped returns
    return xyz[None]


# ----------------------------------------------------------------------------- point-to-point, oracle matches


def test_point_to_point_step_with_oracle_matches_leaves_only_the_damping_and_second_order():
    """The config's damping (1e-3) on a scan of the box street turned by 1 deg and moved 0.3 m:
    one step leaves <= 2e-3 deg, two steps <= 1e-5 deg."""
    p = _box_street(64, 450)[0].reshape(-1, 3)
    p = p[valid_points(p)][None]  # (1, N, 3)
    T = _motion(1.0, (0.3, 0.05, 0.0))
    y = transform_points(torch.as_tensor(T), p)
    w = torch.full(p.shape[:2], 1.0 / p.shape[1], dtype=torch.float64)
    q, t = _qt(np.eye(4))
    errors = []
    for _ in range(2):
        dq, dt = weighted_point_to_point(transform_points(qt_to_matrix(q, t), p), y, w, damping=1e-3)
        q, t = qt_compose(dq, dt, q, t)
        errors.append(_angle_deg(qt_to_matrix(q, t)[0].numpy(), T))
    assert errors[0] <= 2e-3 and errors[1] <= 1e-5, errors


def test_estimate_with_oracle_matches_ends_at_the_true_motion(monkeypatch):
    """The real network (demo recipe: procrustes, input target, 3 steps per level) with every soft
    correspondence replaced by the true position of the point in frame 2: its finest pose is the
    true motion within 1e-4 deg and 1e-4 m, whatever the untrained coarse pose."""
    net, args = tiny_network(pose_solver="procrustes", fine_cost_target="input", solver_iterations=3, fusion="none")
    perturb_zero_initialised(net)
    net.eval()
    T = _motion(1.2, (0.8, -0.1, 0.02), pitch_deg=0.3)
    T_gt = torch.as_tensor(T, dtype=torch.float32)
    state: dict[str, torch.Tensor] = {}
    original_forward = RefinementLevel.forward

    def forward(self, frame1, frame2, coarse, q, t, fov, planes=None, camera=None):
        state["into_level"] = qt_to_matrix(q, t)  # (B, 4, 4) the pose the level warps frame 1 with
        return original_forward(self, frame1, frame2, coarse, q, t, fov, planes, camera)

    def oracle(xyz1: torch.Tensor) -> torch.Tensor:  # warped points (B, H, W, 3) -> T_gt inv(T_est) p
        B = xyz1.shape[0]
        p = xyz1.reshape(B, -1, 3)
        y = transform_points(T_gt.expand(B, 4, 4) @ torch.linalg.inv(state["into_level"]), p)
        state["y"] = y
        return y

    def match(self, xyz1, feat1, xyz2, feat2):
        E = self(xyz1, feat1, xyz2, feat2)
        return E, oracle(xyz1), valid_points(xyz1).reshape(xyz1.shape[0], -1)

    def rematch(self, xyz1, feat1, xyz2, feat2):  # the same points in the same order: the same targets
        return state["y"], valid_points(xyz1).reshape(xyz1.shape[0], -1)

    monkeypatch.setattr(RefinementLevel, "forward", forward)
    monkeypatch.setattr(type(net.refine[0].cost_volume), "match", match)
    monkeypatch.setattr(type(net.refine[0].cost_volume), "rematch", rematch)
    with torch.no_grad():
        out = net(*args, net.init_memory(2))
    coarse = qt_to_matrix(out.q[0], out.t[0]).double().numpy()
    finest = qt_to_matrix(out.q[-1], out.t[-1]).double().numpy()
    for b in range(2):
        assert _angle_deg(coarse[b], T) > 0.5  # the untrained coarse pose is far off
        assert _angle_deg(finest[b], T) < 1e-4
        assert np.abs(finest[b][:3, 3] - T[:3, 3]).max() < 1e-4


# ----------------------------------------------------------------------------- point-to-plane step


def _reference_point_to_plane(p, y, n, w, damping):
    """Independent: the 6-vector minimising sum w (n.(p + x_w x p + x_t - y))^2 + damping |x|^2
    as a stacked least-squares problem, by numpy's lstsq."""
    rows, rhs = [], []
    for pi, yi, ni, wi in zip(p, y, n, w):
        s = math.sqrt(wi)
        # n.(w x p) = w.(p x n)
        rows.append(s * np.concatenate([np.cross(pi, ni), ni]))
        rhs.append(s * ni @ (yi - pi))
    A = np.vstack([np.array(rows), math.sqrt(damping) * np.eye(6)])
    b = np.concatenate([np.array(rhs), np.zeros(6)])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def test_point_to_plane_step_is_the_damped_least_squares_solution():
    g = torch.Generator().manual_seed(0)
    p = torch.randn(1, 40, 3, generator=g, dtype=torch.float64) * 10
    n = torch.nn.functional.normalize(torch.randn(1, 40, 3, generator=g, dtype=torch.float64), dim=-1)
    y = p + 0.2 * torch.randn(1, 40, 3, generator=g, dtype=torch.float64)
    w = torch.rand(1, 40, generator=g, dtype=torch.float64)
    w[0, ::7] = 0.0
    w = w / w.sum()
    dq, dt = weighted_point_to_plane(p, y, n, w, damping=1e-3)
    x = _reference_point_to_plane(p[0].numpy(), y[0].numpy(), n[0].numpy(), w[0].numpy(), 1e-3)
    assert np.allclose(dt[0].numpy(), x[3:], atol=1e-10)
    angle = np.linalg.norm(x[:3])
    axis = x[:3] / angle
    assert np.allclose(dq[0].numpy(), np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis], atol=1e-10)


def test_point_to_plane_steps_register_points_onto_planes_of_a_known_motion():
    """Points on five planes moved by a known motion: the steps recover it (one step is
    second-order close, two are exact to 1e-6), wherever on its plane each match lies. A sign
    error in the rotation column (``n x p`` for ``p x n``) diverges instead."""
    street = _box_street(32, 360)
    T = _motion(0.8, (0.4, -0.1, 0.02), pitch_deg=-0.2)
    target = PlaneTarget(street, FOV)
    frame1 = transform_points(torch.as_tensor(np.linalg.inv(T)), street.reshape(1, -1, 3))  # frame-1 coordinates
    frame1 = frame1 * valid_points(street.reshape(1, -1, 3))[..., None]
    p = frame1[:, ::7]
    conf = valid_points(p).double() / valid_points(p).sum()
    errs = []
    for steps in (1, 2):
        dq, dt = register_to_planes(
            p, conf, target, window=(5, 17), normal_window=(3, 9), gate=1.0, damping=1e-9, iterations=steps
        )
        E = qt_to_matrix(dq, dt)[0].numpy()
        errs.append((_angle_deg(E, T), np.abs(E[:3, 3] - T[:3, 3]).max()))
    assert errs[0][0] < 0.05 and errs[0][1] < 0.02, errs
    assert errs[1][0] < 1e-6 and errs[1][1] < 1e-6, errs


def test_normals_are_the_street_planes_facing_the_sensor_and_zero_where_degenerate():
    street = _box_street(32, 360)
    n = grid_normals(street, (3, 9), 1.0)[0]  # (H, W, 3)
    xyz = street[0]
    ok = valid_points(n)
    assert ok.float().mean() > 0.6
    left_wall = (xyz[..., 1] - 7.0).abs() < 1e-9
    ground = (xyz[..., 2] + 1.73).abs() < 1e-9
    inner = torch.zeros_like(ok)
    inner[2:-2] = True  # away from the rows that end a plane
    for region, normal in ((left_wall, (0.0, -1.0, 0.0)), (ground, (0.0, 0.0, 1.0))):
        sel = region & ok & inner
        # a window that reaches across the edge of two planes tilts its normal; most do not
        close = (n[sel] - torch.tensor(normal, dtype=n.dtype)).norm(dim=-1) < 1e-6
        assert sel.sum() > 50 and close.float().mean() > 0.8
    assert not ok[~valid_points(xyz)].any()  # empty pixels have no normal
    ring = torch.zeros_like(street)
    ring[:, 30] = street[:, 30]  # one ring alone, on the ground 4.4 m around: every neighbourhood is an arc
    assert not valid_points(grid_normals(ring, (3, 9), 1.0)).any()
    index = torch.tensor([[5 * 360 + 3, 20 * 360 + 100]])
    assert torch.equal(normals_at(street, index, (3, 9), 1.0), n.reshape(1, -1, 3)[:, index[0]])


def test_projective_match_finds_the_nearest_point_of_the_window_within_the_gate():
    street = _box_street(16, 120)
    target = PlaneTarget(street, FOV)
    flat = street.reshape(1, -1, 3)
    idx = torch.nonzero(valid_points(flat[0]))[::37, 0]
    pts = flat[:, idx] + torch.tensor([0.03, -0.02, 0.01], dtype=torch.float64)
    index, found = projective_match(pts, target, (3, 7), 0.5)
    assert found.all() and torch.equal(index[0], idx)  # moved 4 cm: each finds its own point
    far = torch.tensor([[[0.0, 0.0, 200.0], [150.0, 3.0, 1.0]]], dtype=torch.float64)  # nothing within the gate
    assert not projective_match(far, target, (3, 7), 0.5)[1].any()
    assert not projective_match(torch.zeros(1, 4, 3, dtype=torch.float64), target, (3, 7), 0.5)[1].any()


def test_geman_mcclure_weights_fall_with_the_residual():
    r = torch.tensor([0.0, 0.1, 0.3, 1.0])
    w = geman_mcclure(r, 0.3)
    assert w[0] == 1.0 and torch.all(w[1:] < w[:-1])
    assert torch.isclose(w[2], torch.tensor(0.25))  # at r = k the weight is (1/2)^2


# ----------------------------------------------------------------------------- kitti-preset pairs


@pytest.fixture(scope="module")
def kitti_pairs():
    """Frames of the kitti preset (sequence 02, seed 0): a straight pair (50 -> 51) and a turn of
    1.05 deg (115 -> 116), as paper-size 64 x 1800 grids of the whole scan (no range crop)."""
    from dvlo4d.data.synth.generate import SynthSequence
    from dvlo4d.data.transforms import project_scan

    seq = SynthSequence("kitti", "02", 120, seed=0)

    def grid(i: int) -> torch.Tensor:
        return project_scan(seq.frame(i).scan[:, :3].astype(np.float32), 64, 1800, *FOV).permute(1, 2, 0)[None]

    grids = {i: grid(i) for i in (50, 51, 115, 116)}
    truth = {(a, b): np.linalg.solve(seq.lidar_pose(a), seq.lidar_pose(b)) for a, b in ((50, 51), (115, 116))}
    return grids, truth


def _level0_register(prev: torch.Tensor, cur: torch.Tensor, start: np.ndarray, steps: int) -> np.ndarray:
    """Level 0 of the paper grid (stride 4 x 8) of ``cur`` warped with ``start`` and re-projected,
    registered onto ``prev`` by ``steps`` point-to-plane steps, uniform confidences -> (4, 4)."""
    q, t = _qt(start, torch.float32)
    x1 = cur[:, ::4, ::8]
    xyz1, _ = warp_and_reproject(x1, x1.clone(), q, t, level_fov(*FOV, 64, 4, 16))
    p = xyz1.reshape(1, -1, 3)
    conf = valid_points(p).float() / valid_points(p).sum()
    dq, dt = register_to_planes(
        p, conf, PlaneTarget(prev, FOV), window=(5, 17), normal_window=(3, 9), gate=1.0, damping=1e-3, iterations=steps
    )
    return qt_to_matrix(*qt_compose(dq, dt, q, t))[0].double().numpy()


def test_point_to_plane_registers_kitti_preset_pairs_from_a_perturbed_start(kitti_pairs):
    """Before any training (uniform confidences), from the truth perturbed by 1 deg and 0.3 m:
    |yaw| <= 0.02 deg and |t| <= 0.06 m after 3 steps; from 0.5 deg of yaw, two steps remove
    > 90 % of it; an identical pair started at the identity stays exactly there."""
    grids, truth = kitti_pairs
    for (a, b), T in truth.items():
        E = _level0_register(grids[a], grids[b], _motion(-1.0, (0.3, 0.0, 0.0)) @ T, 3)
        assert abs(_yaw_deg(E) - _yaw_deg(T)) <= 0.02, (a, b, _yaw_deg(E) - _yaw_deg(T))
        assert np.linalg.norm(E[:3, 3] - T[:3, 3]) <= 0.06
        E = _level0_register(grids[a], grids[b], _motion(0.5) @ T, 2)
        assert abs(_yaw_deg(E) - _yaw_deg(T)) < 0.05
    E = _level0_register(grids[116], grids[116], np.eye(4), 3)
    assert np.array_equal(E, np.eye(4))


def test_point_to_point_onto_nearest_samples_is_biased_where_point_to_plane_is_not(kitti_pairs):
    """Why the plane: on the straight pair started at the truth, hard nearest-neighbour
    point-to-point steps add a turn (the samples of a surface lie on the sensor's own rings);
    point-to-plane stays within 0.01 deg."""
    grids, truth = kitti_pairs
    T = truth[(50, 51)]
    q, t = _qt(T, torch.float32)
    x1 = grids[51][:, ::4, ::8]
    xyz1, _ = warp_and_reproject(x1, x1.clone(), q, t, level_fov(*FOV, 64, 4, 16))
    p = xyz1.reshape(1, -1, 3)
    target = PlaneTarget(grids[50], FOV)
    for _ in range(3):  # point-to-point onto the nearest sample of the same window
        index, found = projective_match(p, target, (5, 17), 1.0)
        y = grids[50].reshape(1, -1, 3)[0, index[0]][None]
        w = found.float() / found.sum()
        dq, dt = weighted_point_to_point(p, y, w, 1e-3)
        q, t = qt_compose(dq, dt, q, t)
        p = transform_points(qt_to_matrix(dq, dt), p) * valid_points(p)[..., None]
    point_to_point = _yaw_deg(qt_to_matrix(q, t)[0].double().numpy()) - _yaw_deg(T)
    plane = _yaw_deg(_level0_register(grids[50], grids[51], T, 3)) - _yaw_deg(T)
    assert abs(plane) < 0.01
    assert abs(point_to_point) > 3 * abs(plane) and abs(point_to_point) > 0.02


# ----------------------------------------------------------------------------- the network


def test_point_to_plane_network_measures_a_shift_and_an_identical_pair_before_training():
    """Untrained: the scans of street_inputs are 0.8 m apart along x; the point-to-plane network says
    0.8 m forward, -0.8 m for the swapped pair, and exactly zero motion for a frame with itself."""
    net, args = tiny_network(pose_solver="point_to_plane", solver_iterations=3)
    net.eval()
    prev, cur = args
    with torch.no_grad():
        ahead = net(prev, cur, net.init_memory(2)).t_re
        back = net(cur, prev, net.init_memory(2)).t_re
        same = net(prev, prev, net.init_memory(2))
    assert torch.allclose(ahead[:, 0], torch.tensor(0.8), atol=0.02) and (ahead[:, 1:].abs() < 0.02).all()
    assert torch.allclose(back[:, 0], torch.tensor(-0.8), atol=0.02)
    assert torch.equal(same.t_re, torch.zeros_like(same.t_re))
    assert torch.equal(same.q_re, torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(2, 4))


def test_point_to_plane_levels_train_their_confidences():
    net, args = tiny_network(pose_solver="point_to_plane", solver_iterations=2)
    names = [n for n, _ in net.named_parameters()]
    assert not any(".head." in n or "match_logit" in n for n in names if n.startswith("refine."))
    assert sum(n.endswith("solver.confidence.weight") for n in names) == 3
    net.train()
    perturb_zero_initialised(net)
    out = net(*args, net.init_memory(2))
    sum(t[:, 0].sum() + q[:, 3].sum() for q, t in zip(out.q[1:], out.t[1:])).backward()
    for i in range(3):
        assert (net.refine[i].solver.confidence.weight.grad != 0).any()


def _flat_ground_scan(H: int = 16, W: int = 256, height: float = 1.73) -> torch.Tensor:
    """A cylindrical-projection scan (1, H, W, 3) of flat ground ``height`` m below the sensor:
    the beams looking down return, the others are empty (zeros)."""
    el = torch.deg2rad(torch.linspace(FOV[0], FOV[1], H))
    az = math.pi - (torch.arange(W) + 0.5) * 2 * math.pi / W
    d = torch.stack([el.cos()[:, None] * az.cos(), el.cos()[:, None] * az.sin(), el.sin()[:, None].expand(H, W)], -1)
    r = torch.where(d[..., 2] < -0.05, height / (-d[..., 2]).clamp_min(0.05), torch.zeros(H, W))
    return (d * r[..., None])[None]


def _scan_only(scan: torch.Tensor) -> FrameInputs:
    """A LiDAR-only network's input from a scan (B, H, W, 3)."""
    return FrameInputs(scan.permute(0, 3, 1, 2))


def test_a_single_plane_gives_a_finite_pose_and_the_coarse_pose_without_planes():
    """Bad input: a scan of nothing but flat ground fixes only height, roll and pitch (the damping
    holds the rest near the coarse pose); a scan with no plane anywhere keeps the coarse pose."""
    ground = _flat_ground_scan()  # (1, H, W, 3)
    net, _ = tiny_network(pose_solver="point_to_plane", solver_iterations=3, fusion="none", solver_gate=3.0)
    perturb_zero_initialised(net)
    net.eval()
    lifted = ground + torch.tensor([0.0, 0.0, 0.1])
    with torch.no_grad():
        out = net(_scan_only(ground), _scan_only(lifted), net.init_memory(1))
    assert all(torch.isfinite(x).all() for x in (*out.q, *out.t, out.q_re, out.t_re))
    assert abs(float(out.t[-1][0, 2]) + 0.1) < 0.01  # the height it can see
    # nothing within the gate anywhere: the levels add nothing to the coarse pose
    far = ground * 0 + torch.where(valid_points(ground)[..., None], torch.tensor([0.0, 0.0, 500.0]), 0.0)
    p = ground.reshape(1, -1, 3)
    conf = valid_points(p).float() / valid_points(p).sum()
    dq, dt = register_to_planes(
        p, conf, PlaneTarget(far, FOV), window=(3, 9), normal_window=(3, 9), gate=1.0, damping=1e-3, iterations=3
    )
    assert torch.equal(dq, torch.tensor([[1.0, 0.0, 0.0, 0.0]])) and torch.equal(dt, torch.zeros(1, 3))


def _rotation_vector(q: torch.Tensor) -> torch.Tensor:
    angle = 2 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0])
    return q[..., 1:] / q[..., 1:].norm(dim=-1, keepdim=True).clamp_min(1e-300) * angle[..., None]


def test_the_damping_pulls_the_unconstrained_directions_to_the_prior_and_leaves_the_rest():
    """Points on one plane z = 0 seen 0.1 m higher: the step toward a prior (w, dt) takes the
    prior's yaw and x/y translation exactly (no plane constrains them) and the height from the
    geometry (its information 1 >> lambda); without a prior those directions stay at zero."""
    g = torch.Generator().manual_seed(1)
    p = torch.cat([torch.rand(1, 200, 2, generator=g, dtype=torch.float64) * 20 - 10, torch.zeros(1, 200, 1)], -1)
    p = p.to(torch.float64)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(1, 200, 3)
    y = p + torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
    w = torch.full((1, 200), 1 / 200, dtype=torch.float64)
    prior = torch.tensor([[0.0, 0.0, 0.05, 0.4, -0.2, 0.7]], dtype=torch.float64)
    dq, dt = weighted_point_to_plane(p, y, n, w, 1e-3, toward=prior)
    w_ = _rotation_vector(dq)
    assert torch.allclose(w_[0, 2], torch.tensor(0.05, dtype=torch.float64), atol=1e-4)
    assert torch.allclose(dt[0, :2], prior[0, 3:5], atol=1e-9)
    assert abs(float(dt[0, 2]) - 0.1) < 2e-3 * 0.6  # lambda / information x |prior - geometry|
    dq0, dt0 = weighted_point_to_plane(p, y, n, w, 1e-3)
    assert torch.allclose(dt0[0, :2], torch.zeros(2, dtype=torch.float64)) and abs(float(dt0[0, 2]) - 0.1) < 1e-3


def test_with_the_head_prior_a_flat_ground_takes_the_heads_motion_along_the_ground():
    """The flat-ground scan again (height its only translation): each level's pose head says
    +0.1 m along x; with ``solver_prior: head`` the three refinement levels add 0.3 m along x
    to what the identity prior gives, and the height is the geometry's in both."""
    ground = _flat_ground_scan()  # (1, H, W, 3)
    lifted = ground + torch.tensor([0.0, 0.0, 0.1])
    kw = dict(pose_solver="point_to_plane", solver_iterations=3, fusion="none", solver_gate=3.0)
    with_head, _ = tiny_network(solver_prior="head", **kw)
    plain, _ = tiny_network(**kw)
    perturb_zero_initialised(plain)
    missing = with_head.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(".head." in k for k in missing)
    for level in with_head.refine:
        with torch.no_grad():
            level.head.fc_t.bias.copy_(torch.tensor([0.1, 0.0, 0.0]))
    outs = []
    for net in (plain, with_head):
        net.eval()
        with torch.no_grad():
            outs.append(net(_scan_only(ground), _scan_only(lifted), net.init_memory(1)))
    a, b = outs[0].t[-1][0], outs[1].t[-1][0]
    assert abs(float(b[0] - a[0]) - 0.3) < 0.02, (a, b)
    assert abs(float(a[2]) + 0.1) < 0.01 and abs(float(b[2]) + 0.1) < 0.01


def test_the_head_prior_trains_the_heads():
    net, args = tiny_network(pose_solver="point_to_plane", solver_iterations=2, solver_prior="head")
    net.train()
    perturb_zero_initialised(net)
    out = net(*args, net.init_memory(2))
    sum(t[:, 0].sum() for t in out.t[1:]).backward()
    for level in net.refine:
        assert (level.head.fc_t.weight.grad != 0).any() and (level.solver.confidence.weight.grad != 0).any()


def test_point_to_plane_config_is_validated():
    with pytest.raises(ValueError, match="solver_gate"):
        tiny_network(pose_solver="point_to_plane", solver_gate=0)
    with pytest.raises(ValueError, match="solver_window"):
        tiny_network(pose_solver="point_to_plane", solver_window="[5]")
    with pytest.raises(ValueError, match="point_to_plane"):
        tiny_network(pose_solver="plane")
    with pytest.raises(ValueError, match="solver_prior"):
        tiny_network(pose_solver="procrustes", solver_prior="head")
    with pytest.raises(ValueError, match="solver_prior"):
        tiny_network(pose_solver="point_to_plane", solver_prior="zero")


def _reference_normals_at(xyz: torch.Tensor, index: torch.Tensor, window, radius: float) -> torch.Tensor:
    """The plane fit as it was before normals were kept per target (commit a19cf11): per batch
    image, gathered with ``gather`` over (B, M, P) windows, every call fitting every pixel."""
    from dvlo4d.model.grouping import window_offsets
    from dvlo4d.model.point_to_plane import MIN_NORMAL_POINTS, MIN_SPREAD_RATIO

    B, H, W, _ = xyz.shape
    dh, dw = window_offsets(window)
    pts = xyz.reshape(B, H * W, 3)
    row, col = index // W, index % W
    rows = row[..., None] + dh
    flat = rows.clamp(0, H - 1) * W + (col[..., None] + dw) % W
    nb = pts.gather(1, flat.reshape(B, -1, 1).expand(-1, -1, 3)).reshape(*flat.shape, 3)
    centre = pts.gather(1, index[..., None].expand(-1, -1, 3))
    d = nb - centre[:, :, None]
    ok = (rows >= 0) & (rows < H) & valid_points(nb) & (d.square().sum(-1) <= radius * radius)
    ok = ok & valid_points(centre)[..., None]
    d = d * ok[..., None]
    count = ok.sum(-1).to(xyz.dtype)[..., None, None].clamp_min(1)
    m = d.sum(2)[..., None] / count
    cov = torch.einsum("bmpi,bmpj->bmij", d, d) / count - m @ m.transpose(-1, -2)
    cov = cov.double() + 1e-12 * torch.eye(3, dtype=torch.float64)
    evals, evecs = torch.linalg.eigh(cov)
    normal = evecs[..., 0].to(xyz.dtype)
    good = (count[..., 0, 0] >= MIN_NORMAL_POINTS) & (evals[..., 1] > MIN_SPREAD_RATIO * evals[..., 2])
    facing = torch.where((normal * centre).sum(-1, keepdim=True) > 0, -normal, normal)
    return torch.where(good[..., None], facing, torch.zeros_like(facing))


def test_normals_kept_per_target_equal_a_fit_at_every_call(kitti_pairs):
    """The normals a PlaneTarget keeps (each matched pixel fitted once over all levels and steps)
    are the ones the old per-call fit gives, over a batch of two frames and overlapping calls;
    another window or radius is fitted afresh, and the pose of three re-matched steps is the same."""
    grids, truth = kitti_pairs
    xyz = torch.cat([grids[50], grids[115]])  # (2, 64, 1800, 3)
    target = PlaneTarget(xyz, FOV)
    g = torch.Generator().manual_seed(0)
    for call in range(3):  # overlapping random pixel sets, the second call mostly kept ones
        index = torch.randint(0, 64 * 1800, (2, 4000), generator=g)
        if call == 1:
            index[:, :3000] = index.roll(1, 0)[:, :3000]
        expected = _reference_normals_at(xyz, index, (3, 9), 1.0)
        assert torch.allclose(target.normals(index, (3, 9), 1.0), expected, atol=1e-5)
        assert torch.allclose(normals_at(xyz, index, (3, 9), 1.0), expected, atol=1e-5)
    assert torch.allclose(target.normals(index, (3, 5), 0.5), _reference_normals_at(xyz, index, (3, 5), 0.5), atol=1e-5)
    # the whole step: the same pose as with normals fitted at every call
    q, t = _qt(_motion(-1.0, (0.3, 0.0, 0.0)) @ truth[(115, 116)], torch.float32)
    x1 = grids[116][:, ::4, ::8]
    xyz1, _ = warp_and_reproject(x1, x1.clone(), q, t, level_fov(*FOV, 64, 4, 16))
    p = xyz1.reshape(1, -1, 3)
    conf = valid_points(p).float() / valid_points(p).sum()
    kept = register_to_planes(
        p,
        conf,
        PlaneTarget(grids[115], FOV),
        window=(5, 17),
        normal_window=(3, 9),
        gate=1.0,
        damping=1e-3,
        iterations=3,
    )
    refit = PlaneTarget(grids[115], FOV)
    refit.normals = lambda index, window, radius: _reference_normals_at(refit.xyz, index, window, radius)
    again = register_to_planes(
        p, conf, refit, window=(5, 17), normal_window=(3, 9), gate=1.0, damping=1e-3, iterations=3
    )
    assert torch.allclose(kept[0], again[0], atol=1e-6) and torch.allclose(kept[1], again[1], atol=1e-6)
