"""The camera's photometric terms of the point-to-plane steps (dvlo4d/model/photometric.py): their
Jacobian against finite differences, the projector onto the directions the planes leave free,
and on a tunnel pair the motion along the walls recovered without disturbing what the planes fix."""

from __future__ import annotations

import math

import pytest
import torch

from dvlo4d.config import load_config
from dvlo4d.geometry import matrix_to_quat, quat_rotate, quat_to_matrix
from dvlo4d.model.grouping import valid_points
from dvlo4d.model.network import DVLO4D
from dvlo4d.model.photometric import PhotometricTarget
from dvlo4d.model.point_to_plane import PlaneTarget, register_to_planes, weak_directions
from dvlo4d.model.pose_solver import axis_angle_to_quat
from dvlo4d.model.precision import compose_pose
from dvlo4d.model.predict import frame_inputs
from tests.helpers.tunnel_pairs import DEMO, tunnel_chunk

# LiDAR x forward, y left, z up -> camera x right, y down, z forward; f = 40 px on a 48 x 64 image
LIDAR_TO_IMAGE = torch.tensor(
    [[32.0, -40.0, 0.0, 0.0], [24.0, 0.0, -40.0, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64
)


def _smooth_image() -> torch.Tensor:
    """(1, 1, 3, 48, 64) a smooth colour pattern (bilinear samples ~ the function itself)."""
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    channels = [torch.sin(u / 5 + k) + torch.cos(v / 7 - k) + 0.5 * torch.sin((u + v) / 9 + 2 * k) for k in range(3)]
    return torch.stack(channels)[None, None].double()


def _points(n: int = 300) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    x = 5 + 10 * torch.rand(n, generator=g)
    return torch.stack(
        [x, (torch.rand(n, generator=g) - 0.5) * 0.5 * x, (torch.rand(n, generator=g) - 0.5) * 0.4 * x], -1
    )[None].double()  # (1, n, 3) inside the camera's view


def _target(points: torch.Tensor, image: torch.Tensor, weight: float = 1.0) -> PhotometricTarget:
    view = (image, LIDAR_TO_IMAGE[None, None])
    size = torch.tensor([[[48, 64]]])
    return PhotometricTarget(points, view, view, size, weight=weight, kernel=1e6, threshold=1.0)


def test_the_normal_equations_hold_the_jacobian_of_the_colour_residual():
    """H = beta mean_i J_i^T J_i and rhs = -beta mean_i J_i^T e_i with J_i the derivative of the
    sampled colours under a left step (w, dt) of the moved points: against central differences of
    the residual itself (kernel wide: equal weights)."""
    points, image = _points(), _smooth_image()
    target = _target(points, image, weight=2.0)
    q0 = axis_angle_to_quat(torch.tensor([[0.0, 0.0, 0.02]], dtype=torch.float64))
    t0 = torch.tensor([[0.3, -0.05, 0.02]], dtype=torch.float64)
    H, rhs = target.normal_equations(q0, t0, 1)
    template, seen, prev, _ = target._at_stride(1)

    def residual(x: torch.Tensor) -> torch.Tensor:  # (6,) -> (n, 3) colours of the stepped points
        q, t = compose_pose(axis_angle_to_quat(x[None, :3]), x[None, 3:], q0, t0)
        moved = quat_rotate(q[:, None], points) + t[:, None]
        uv = (moved @ LIDAR_TO_IMAGE[:, :3].T)[0]
        uv = uv[:, :2] / uv[:, 2:]
        grid = torch.stack([(uv[:, 0] + 0.5) / 64 * 2 - 1, (uv[:, 1] + 0.5) / 48 * 2 - 1], -1)
        colours = torch.nn.functional.grid_sample(prev[0], grid[None, None], align_corners=False)[0, :, 0].T
        return colours - template[0, 0]

    eps = 1e-4
    J = torch.stack(
        [(residual(eps * e) - residual(-eps * e)) / (2 * eps) for e in torch.eye(6, dtype=torch.float64)], -1
    )
    ok = seen[0, 0]
    assert ok.sum() > 250
    J, e = J[ok], residual(torch.zeros(6, dtype=torch.float64))[ok]  # (n, 3, 6), (n, 3)
    H_fd = 2.0 * torch.einsum("nci,ncj->ij", J, J) / len(J)
    rhs_fd = -2.0 * torch.einsum("nci,nc->i", J, e) / len(J)
    assert torch.allclose(H, H_fd[None], rtol=0.05, atol=0.05 * H_fd.abs().max().item())
    assert torch.allclose(rhs, rhs_fd[None], rtol=0.05, atol=0.05 * rhs_fd.abs().max().item())


def test_a_gauss_newton_step_on_the_colours_alone_recovers_a_small_motion():
    """The current camera sees each point where the previous camera sees it moved by a known
    motion (its projection is the previous one's times that motion): one step from the identity
    lands near the motion."""
    points, image = _points(), _smooth_image()
    truth_q = axis_angle_to_quat(torch.tensor([[0.0, 0.004, -0.006]], dtype=torch.float64))
    truth_t = torch.tensor([[0.15, 0.04, -0.03]], dtype=torch.float64)
    motion = torch.eye(4, dtype=torch.float64)
    motion[:3, :3], motion[:3, 3] = quat_to_matrix(truth_q)[0], truth_t[0]
    current = (image, (LIDAR_TO_IMAGE @ motion)[None, None])
    previous = (image, LIDAR_TO_IMAGE[None, None])
    target = PhotometricTarget(
        points, current, previous, torch.tensor([[[48, 64]]]), weight=1.0, kernel=1e6, threshold=1.0
    )
    identity = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    H, rhs = target.normal_equations(identity, torch.zeros(1, 3, dtype=torch.float64), 1)
    x = torch.linalg.solve(H, rhs)[0]
    want = torch.cat([2 * truth_q[0, 1:], truth_t[0]])
    assert torch.allclose(x[:3], want[:3], atol=5e-4) and torch.allclose(x[3:], want[3:], atol=5e-3), (x, want)


def test_weak_directions_project_onto_the_eigenvectors_below_the_threshold():
    g = torch.Generator().manual_seed(1)
    basis, _ = torch.linalg.qr(torch.randn(6, 6, generator=g, dtype=torch.float64))
    evals = torch.tensor([1e-4, 3e-3, 0.5, 1.0, 2.0, 4.0], dtype=torch.float64)
    H = (basis * evals) @ basis.T
    P = weak_directions(H[None], 0.05)[0]
    assert torch.allclose(P, basis[:, :2] @ basis[:, :2].T, atol=1e-9)
    assert torch.allclose(P @ P, P, atol=1e-9)
    assert torch.allclose(weak_directions(H[None], 10.0)[0], torch.eye(6, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(weak_directions(H[None], 1e-6)[0], torch.zeros(6, 6, dtype=torch.float64))


def _register(batch, pair: int, offset: float, weight: float) -> tuple[float, float]:
    """(forward error m, yaw error deg) after three levels of three point-to-plane steps (demo
    recipe) from the true pose moved ``offset`` m along the LiDAR x axis, with the photometric
    terms of ``weight`` (0: planes only), strides 4, 2, 1 as the levels run."""
    model = load_config(DEMO).model
    prev, cur = (batch.grids[:, pair + i].permute(0, 2, 3, 1) for i in (0, 1))
    truth = batch.rel_poses[:, pair]
    q, t = matrix_to_quat(truth[:, :3, :3]), truth[:, :3, 3] + torch.tensor([offset, 0.0, 0.0])
    planes = PlaneTarget(prev, (model.fov_up_deg, model.fov_down_deg))
    points = cur.reshape(1, -1, 3)
    views = [(batch.images[:, pair + i], batch.lidar_to_image[:, pair + i]) for i in (1, 0)]
    camera = PhotometricTarget(points, *views, batch.image_size, weight=weight, kernel=0.5, threshold=0.05)
    confidence = valid_points(points).float() / valid_points(points).sum()
    for stride in (4, 2, 1):
        moved = torch.where(valid_points(points)[..., None], quat_rotate(q[:, None], points) + t[:, None], 0.0)
        dq, dt = register_to_planes(
            moved,
            confidence,
            planes,
            window=model.solver_window,
            normal_window=model.solver_normal_window,
            gate=model.solver_gate,
            damping=model.solver_damping,
            iterations=3,
            extra_terms=camera.terms_for_level((q, t), stride) if weight > 0 else None,
        )
        q, t = compose_pose(dq, dt, q, t)
    R = quat_to_matrix(q)[0] @ truth[0, :3, :3].T
    return float(t[0, 0] - truth[0, 0, 3]), math.degrees(math.atan2(R[1, 0], R[0, 0]))


@pytest.mark.slow
def test_in_a_tunnel_the_camera_fixes_the_motion_the_planes_leave_free(tmp_path):
    """From the true pose moved 0.4 m along the track (either way), the planes alone leave most
    of it (their information along the walls is ~1e-3 of the rest); with the photometric terms
    every pair ends within 10 cm, and the yaw stays within 0.01 deg of the truth."""
    pytest.importorskip("embreex")
    batch = tunnel_chunk(tmp_path)
    planes_only, with_camera = [], []
    for pair in (0, 3, 6):
        for offset in (-0.4, 0.4):
            planes_only.append(_register(batch, pair, offset, 0.0))
            with_camera.append(_register(batch, pair, offset, 0.3))
    assert sum(abs(f) > 0.2 for f, _ in planes_only) >= 4, planes_only
    assert all(abs(f) < 0.1 and abs(yaw) < 0.01 for f, yaw in with_camera), with_camera


@pytest.mark.slow
def test_the_network_uses_the_images_only_with_the_photometric_terms(tmp_path):
    """On a tunnel pair an untrained demo network's pose moves when its images are replaced by
    noise with ``model.photometric_weight`` > 0; a LiDAR-only network (``fusion: none``) takes no
    photometric terms (its pose is the same with the weight set or not)."""
    pytest.importorskip("embreex")
    batch = tunnel_chunk(tmp_path)

    def forward(overrides: list[str], noise: bool = False) -> torch.Tensor:
        torch.manual_seed(0)
        net = DVLO4D(load_config(DEMO, ["model.solver_prior=head", *overrides]).model).eval()
        prev, cur = frame_inputs(batch, 0), frame_inputs(batch, 1)
        if noise:
            g = torch.Generator().manual_seed(0)
            prev, cur = (
                type(f)(f.grid, torch.randn(f.image.shape, generator=g), f.lidar_to_image, f.image_size)
                for f in (prev, cur)
            )
        with torch.no_grad():
            return net(prev, cur, net.init_memory(1)).t[-1][0]

    camera = forward(["model.photometric_weight=0.3"])
    assert (camera - forward(["model.photometric_weight=0.3"], noise=True)).abs().max() > 0.1
    truth = batch.rel_poses[0, 0, 0, 3]  # ~1 m forward; the untrained head says ~0
    assert abs(camera[0] - truth) < abs(forward([])[0] - truth) - 0.3
    lidar = ["model.fusion=none"]
    assert torch.equal(forward(lidar), forward([*lidar, "model.photometric_weight=0.3"]))


def test_the_photometric_keys_are_checked():
    with pytest.raises(Exception, match="photometric_weight"):
        load_config(DEMO, ["model.photometric_weight=0.3", "model.pose_solver=regression"])
    with pytest.raises(Exception, match="photometric_strides"):
        load_config(DEMO, ["model.photometric_strides=[1,2]"])
    with pytest.raises(Exception, match="photometric"):
        load_config(DEMO, ["model.photometric_weight=-1"])


def test_points_no_camera_sees_add_nothing():
    """Points behind the camera or outside its image, and empty points: zero terms, no NaN, and a
    pair of frames where one sees points and the other none keeps its own terms."""
    image = _smooth_image()
    behind = _points() * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    empty = torch.zeros_like(behind)
    identity = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    for points in (behind, empty):
        H, rhs = _target(points, image).normal_equations(identity, torch.zeros(1, 3, dtype=torch.float64), 2)
        assert torch.equal(H, torch.zeros_like(H)) and torch.equal(rhs, torch.zeros_like(rhs))
    both = torch.cat([_points(), behind])  # (2, n, 3): frame 0 seen, frame 1 not
    view = (image.expand(2, -1, -1, -1, -1), LIDAR_TO_IMAGE[None, None].expand(2, -1, -1, -1))
    target = PhotometricTarget(both, view, view, torch.tensor([[[48, 64]]] * 2), weight=1.0, kernel=1e6, threshold=1.0)
    t0 = torch.tensor([[0.3, 0.0, 0.0]] * 2, dtype=torch.float64)
    H, rhs = target.normal_equations(identity.expand(2, -1), t0, 1)
    alone, _ = _target(_points(), image).normal_equations(identity, t0[:1], 1)
    assert torch.allclose(H[0], alone[0]) and torch.equal(H[1], torch.zeros_like(H[1]))
    assert torch.isfinite(rhs).all()
