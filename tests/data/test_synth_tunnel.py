"""The ``tunnel`` preset: a closed road tunnel whose smooth walls leave the motion along the track
unobservable to a LiDAR while its panels show it to the camera; KISS-ICP slips there."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("embreex")

from dvlo4d.data import kitti as K  # noqa: E402
from dvlo4d.data.synth import SynthSequence, generate_dataset  # noqa: E402
from dvlo4d.data.synth.presets import get_preset  # noqa: E402
from dvlo4d.data.synth.world import TUNNEL_HEIGHT, TUNNEL_WALL  # noqa: E402
from dvlo4d.metrics import kitti_odometry_errors  # noqa: E402
from dvlo4d.projection import cylindrical_pixels  # noqa: E402

SEED = 3


@pytest.fixture(scope="module")
def tunnel() -> SynthSequence:
    return SynthSequence("tunnel", "00", 40, SEED)


def _world_points(sim: SynthSequence, i: int) -> np.ndarray:
    scan = sim.frame(i).scan[:, :3].astype(np.float64)
    pose = sim.world_pose(i)
    return scan @ pose[:3, :3].T + pose[:3, 3]


def test_tunnel_writes_the_kitti_layout_for_any_seed(tmp_path):
    """Any seed and sequence id: the KITTI reader opens it; one seed gives identical scans."""
    for seed in (0, 11):
        generate_dataset(tmp_path / str(seed), "tunnel", ["00", "07"], 4, seed)
        for seq in ("00", "07"):
            s = K.open_sequence(tmp_path / str(seed), seq)
            assert len(s) == 4 and s.image(0).shape == (64, 192, 3)
    again = SynthSequence("tunnel", "07", 4, 11).frame(2).scan
    assert np.array_equal(K.open_sequence(tmp_path / "11", "07").scan(2), again)
    assert SynthSequence("tunnel", "07", 4, 0).style.name == "tunnel"


def test_the_lidar_sees_a_closed_tube_of_walls_ceiling_and_road(tunnel):
    """Almost every beam returns (no sky, no portal in range) and every point lies inside the
    tube: within the wall distance of the road's centre line and under the ceiling; the camera
    sees sky only through the far portal (> 100 m ahead, < 1 % of the image)."""
    spec = get_preset("tunnel").lidar
    for i in (0, 39):
        pts = _world_points(tunnel, i)
        assert len(pts) > 0.9 * spec.beams * spec.columns
        centre, _ = tunnel.network.main.at(np.arange(0.0, tunnel.network.main.length, 0.25))
        lateral = torch.cdist(torch.from_numpy(pts[:, :2]), torch.from_numpy(centre)).min(1).values.numpy()
        # points beyond the road's start lie on the tunnel's straight extension behind it
        h0 = tunnel.network.main.heading[0]
        ahead = (pts[:, :2] - centre[0]) @ [math.cos(h0), math.sin(h0)] > 0
        assert np.quantile(lateral[ahead], 0.999) < TUNNEL_WALL + 0.15
        ground = tunnel.world.terrain.height(pts[:, :2])
        assert np.all(pts[:, 2] - ground < TUNNEL_HEIGHT + 1.0)
        depth = tunnel.frame(i).depth
        assert (depth == 0).mean() < 0.01 and depth.max() > 100.0


def _normals(scan: np.ndarray, H: int = 32, W: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
    """Points (M, 3) and unit normals (M, 3) from the range image's neighbour differences."""
    xyz = torch.from_numpy(scan[:, :3].astype(np.float64))
    row, col = cylindrical_pixels(xyz, H, W)
    grid = torch.full((H, W, 3), float("nan"), dtype=xyz.dtype)
    grid[row, col] = xyz
    n = torch.cross(grid.roll(-1, 1)[1:-1] - grid.roll(1, 1)[1:-1], grid[2:] - grid[:-2], dim=-1)
    ok = ~torch.isnan(n).any(-1) & (n.norm(dim=-1) > 1e-9) & ~torch.isnan(grid[1:-1]).any(-1)
    return grid[1:-1][ok], n[ok] / n[ok].norm(dim=-1, keepdim=True)


def _residual(src: torch.Tensor, dst: torch.Tensor, normals: torch.Tensor, T: np.ndarray) -> float:
    """Mean |n . (T p - q)| (clamped at 1 m) of source points against their nearest target points."""
    moved = src @ torch.from_numpy(T[:3, :3]).T + torch.from_numpy(T[:3, 3])
    idx = torch.cat([torch.cdist(m, dst).argmin(1) for m in moved.split(2048)])
    return float(((moved - dst[idx]) * normals[idx]).sum(1).abs().clamp(max=1.0).mean())


def _shifted(T: np.ndarray, axis: int, metres: float) -> np.ndarray:
    D = np.eye(4)
    D[axis, 3] = metres
    return T @ D


@pytest.mark.slow
def test_on_a_straight_the_geometry_cannot_place_the_motion_along_the_track():
    """Scan i moved by the true motion onto scan i-1's surfaces: on a straight of the tunnel,
    0.3 m more or less along the track changes the point-to-plane residual by < 10 % (either
    way: the minimum is not even at the truth), 0.3 m sideways or up triples it; on the tiny
    preset's street of the same seed 0.3 m along the track raises it by > 50 %."""
    ratios = {}
    for preset in ("tunnel", "tiny"):
        sim = SynthSequence(preset, "00", 41, SEED)
        assert np.ptp(np.unwrap(sim.network.main.heading[: int(30 / 0.5)])) < 1e-6, "not a straight in this seed"
        i = 40
        T = np.linalg.solve(sim.lidar_pose(i - 1), sim.lidar_pose(i))
        assert T[0, 3] > 0.5, "the vehicle hardly moves"
        dst, normals = _normals(sim.frame(i - 1).scan)
        src = torch.from_numpy(sim.frame(i).scan[::3, :3].astype(np.float64))
        good = _residual(src, dst, normals, T)
        ratios[preset] = [
            _residual(src, dst, normals, _shifted(T, a, d)) / good for a in (0, 1, 2) for d in (0.3, -0.3)
        ]
    tunnel, tiny = np.array(ratios["tunnel"]), np.array(ratios["tiny"])
    assert np.all(np.abs(tunnel[:2] - 1.0) < 0.1) and np.all(tunnel[2:] > 3.0), ratios
    assert np.all(tiny[:2] > 1.5), ratios


def test_the_camera_sees_the_motion_along_the_track(tunnel):
    """The walls' panels are textured: the image of frame i+1 differs from frame i's (the scene
    moved under the camera) far more than two renders of one frame (identical)."""
    a, b = tunnel.frame(20).image.astype(np.float64), tunnel.frame(21).image.astype(np.float64)
    assert np.array_equal(a, tunnel.frame(20).image)
    assert np.abs(a - b).mean() > 8.0
    assert a.std() > 20.0  # panels of different shades, not a uniform grey


def test_every_tunnel_looks_alike_in_colour():
    """The panels' colours and the light are the same in every sequence (a network trained on a
    few sequences meets no unseen colour on held-out ones): the mean colour of two sequences of
    different seeds agrees within 10 %, although their panels differ pixel by pixel."""
    a = SynthSequence("tunnel", "00", 31, 0).frame(30).image.reshape(-1, 3).astype(np.float64)
    b = SynthSequence("tunnel", "20", 31, 1000).frame(30).image.reshape(-1, 3).astype(np.float64)
    assert np.all(np.abs(a.mean(0) - b.mean(0)) < 0.1 * a.mean(0)), (a.mean(0), b.mean(0))
    assert np.abs(a - b).mean() > 10.0


def test_the_tunnel_has_bends_and_straights():
    """The driven path has straights (no yaw for 5 s) and bends (>= 0.5 deg per frame)."""
    sim = SynthSequence("tunnel", "00", 600, SEED)
    yaw = np.unwrap([math.atan2(P[1, 0], P[0, 0]) for P in (sim.lidar_pose(i) for i in range(600))])
    rate = np.degrees(np.abs(np.diff(yaw)))
    assert (rate < 0.05).sum() > 50 and (rate > 0.5).sum() > 20, (np.sort(rate)[[0, -1]],)


@pytest.mark.slow
def test_kiss_icp_slips_in_the_tunnel():
    """KISS-ICP's t_rel (50 m segments) on 150 tunnel frames is >= 3x its t_rel on the tiny
    preset's world of the same seed and length."""
    pytest.importorskip("kiss_icp")
    from dvlo4d.evaluation.baselines import kiss_icp_poses

    t_rel = {}
    for preset in ("tiny", "tunnel"):
        sim = SynthSequence(preset, "00", 150, 0)
        frames = [sim.frame(i) for i in range(150)]
        est = kiss_icp_poses(f.scan for f in frames)
        t_rel[preset] = kitti_odometry_errors(np.stack([f.pose for f in frames]), est, (50.0,)).t_rel
    assert t_rel["tunnel"] >= 3 * t_rel["tiny"], t_rel


def test_a_world_folder_holds_one_preset(tmp_path: Path):
    """The demo plan's world folder records its preset; another preset there is an error naming
    the folder; a folder of sequences without the record is a tiny world (as written before)."""
    from dvlo4d.demo.plan import DemoPlan, claim_world
    from dvlo4d.errors import DVLO4DError

    claim_world(DemoPlan(tmp_path / "a", preset="tunnel"))
    claim_world(DemoPlan(tmp_path / "a", preset="tunnel"))
    with pytest.raises(DVLO4DError, match=r"holds a synthetic world of preset 'tunnel', not 'tiny'.*--world"):
        claim_world(DemoPlan(tmp_path / "a"))
    (tmp_path / "b" / "kitti" / "sequences" / "00").mkdir(parents=True)
    with pytest.raises(DVLO4DError, match=str(tmp_path / "b")):
        claim_world(DemoPlan(tmp_path / "b", preset="tunnel"))
    claim_world(DemoPlan(tmp_path / "b"))
