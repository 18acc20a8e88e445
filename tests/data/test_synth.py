"""The synthetic world: KITTI layout, determinism, sensor models agreeing with each other and
with the ground truth, non-degenerate structure (ICP tracks it), CLI and benchmark."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("embreex")

from dvlo4d import cli  # noqa: E402
from dvlo4d.data import kitti as K  # noqa: E402
from dvlo4d.data.synth import (  # noqa: E402
    SynthSequence,
    generate_dataset,
    raycast,  # noqa: E402
)
from dvlo4d.data.synth.mesh import boxes  # noqa: E402
from dvlo4d.errors import DVLO4DError  # noqa: E402
from dvlo4d.geometry import kitti_relative_lidar_poses, transform_points  # noqa: E402
from dvlo4d.projection import cylindrical_pixels, project_to_image  # noqa: E402

SEED, FRAMES = 5, 30


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, "tiny", ["00", "01"], FRAMES, SEED)
    return root


# ----------------------------------------------------------------------------- helpers


def _tree_files(root: Path, seq: str) -> dict[str, bytes]:
    files = {
        p.relative_to(root).as_posix(): p.read_bytes() for p in (root / "sequences" / seq).rglob("*") if p.is_file()
    }
    files[f"poses/{seq}.txt"] = (root / "poses" / f"{seq}.txt").read_bytes()
    return files


def _nearest(query: torch.Tensor, ref: torch.Tensor, chunk: int = 2048) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance and index (M,) of the nearest ``ref`` (N, 3) point of each ``query`` (M, 3) point."""
    d, i = zip(*(torch.cdist(q.float(), ref.float()).min(1) for q in query.split(chunk)))
    return torch.cat(d), torch.cat(i)


def _surface(scan: np.ndarray, H: int = 32, W: int = 512, radius: float = 35.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Points (M, 3) of a scan within ``radius`` and their unit surface normals (M, 3), from the
    scan's own range image: the cross product of the horizontal and vertical neighbour
    differences, kept where all four neighbours lie within 0.5 m of each other (no edges)."""
    xyz = torch.from_numpy(scan[:, :3].astype(np.float64))
    xyz = xyz[xyz.norm(dim=1) < radius]
    row, col = cylindrical_pixels(xyz, H, W)
    grid = torch.full((H, W, 3), float("nan"), dtype=xyz.dtype)
    grid[row, col] = xyz
    left, right = grid.roll(1, 1)[1:-1], grid.roll(-1, 1)[1:-1]
    up, down = grid[:-2], grid[2:]
    n = torch.cross(right - left, down - up, dim=-1)
    ok = ((right - left).norm(dim=-1) < 1.0) & ((down - up).norm(dim=-1) < 1.5) & (n.norm(dim=-1) > 1e-9)
    centre = grid[1:-1]
    ok &= ~torch.isnan(centre).any(-1)
    return centre[ok], n[ok] / n[ok].norm(dim=-1, keepdim=True)


def _point_to_plane(src: torch.Tensor, dst: torch.Tensor, dst_n: torch.Tensor, T: np.ndarray) -> torch.Tensor:
    """|n . (T p - q)| of each source point against its nearest target point q."""
    moved = transform_points(torch.from_numpy(T), src)
    _, idx = _nearest(moved, dst)
    return ((moved - dst[idx]) * dst_n[idx]).sum(1).abs()


def _se3_exp(xi: torch.Tensor) -> np.ndarray:
    """4x4 transform of a twist (rotation vector, translation) (6,), first order in translation."""
    w, t = xi[:3].numpy(), xi[3:].numpy()
    theta = max(float(np.linalg.norm(w)), 1e-12)
    Wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    R = np.eye(3) + np.sin(theta) / theta * Wx + (1 - np.cos(theta)) / theta**2 * Wx @ Wx  # Rodrigues
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _icp(src: torch.Tensor, dst: torch.Tensor, dst_n: torch.Tensor, iters: int = 25) -> np.ndarray:
    """Point-to-plane ICP (Gauss-Newton, trimmed by a shrinking distance gate) from identity."""
    T = np.eye(4)
    for it in range(iters):
        gate = max(0.3, 2.0 * 0.85**it)
        moved = transform_points(torch.from_numpy(T), src)
        dist, idx = _nearest(moved, dst)
        ok = dist < gate
        p, q, n = moved[ok], dst[idx[ok]], dst_n[idx[ok]]
        r = ((p - q) * n).sum(1)  # (M,)
        J = torch.cat([torch.cross(p, n, dim=1), n], 1)  # d r / d (w, t) for a left update
        xi = torch.linalg.solve(J.T @ J + 1e-9 * torch.eye(6, dtype=J.dtype), -J.T @ r)
        T = _se3_exp(xi) @ T
    return T


# ----------------------------------------------------------------------------- layout


def test_sequences_load_with_the_kitti_reader(tiny_root):
    assert K.list_sequences(tiny_root) == ["00", "01"]
    for seq_id in ("00", "01"):
        seq = K.open_sequence(tiny_root, seq_id)
        assert len(seq) == FRAMES and seq.labeled and seq.has_images
        np.testing.assert_allclose(seq.times, 0.1 * np.arange(FRAMES), atol=1e-12)
        np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-12)
        assert seq.image(5).shape == (64, 192, 3)
        scan = seq.scan(5)
        assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 5000
        rng = np.linalg.norm(scan[:, :3], axis=1)
        assert rng.min() > 2.3 and rng.max() < 120.2
        assert scan[:, 3].min() >= 0.0 and scan[:, 3].max() <= 1.0 and scan[:, 3].std() > 0.05
        # KITTI-like calibration: LiDAR x (forward) is the camera's optical axis z
        assert seq.calib.Tr[2, 0] > 0.999 and abs(seq.calib.P2[0, 0] / 718.856 - 192 / 1241) < 1e-9


def test_poses_file_holds_cam0_poses_of_the_lidar_trajectory(tiny_root):
    seq = K.open_sequence(tiny_root, "01")
    sim = SynthSequence("tiny", "01", FRAMES, SEED)
    P = np.stack([sim.lidar_pose(i) for i in range(FRAMES)])
    expected = np.linalg.solve(P[:-1], P[1:])  # T_rel in the LiDAR frame
    np.testing.assert_allclose(kitti_relative_lidar_poses(seq.poses, seq.calib.Tr), expected, atol=1e-9)


def test_two_runs_are_byte_identical_and_sequences_have_their_own_seed(tiny_root, tmp_path):
    # sequence 01 alone, in another run, equals 01 generated after 00
    generate_dataset(tmp_path / "a", "tiny", ["01"], FRAMES, SEED)
    assert _tree_files(tmp_path / "a", "01") == _tree_files(tiny_root, "01")
    generate_dataset(tmp_path / "b", "tiny", ["01"], FRAMES, SEED + 1)
    other = K.open_sequence(tmp_path / "b", "01")
    same = K.open_sequence(tiny_root, "01")
    assert not np.array_equal(other.scan(3), same.scan(3)) and not np.array_equal(other.image(3), same.image(3))
    assert not np.allclose(other.poses, same.poses, atol=1e-3)  # another trajectory, too


# ----------------------------------------------------------------------------- sensors agree


def test_lidar_points_land_where_the_camera_sees_the_same_surface(tiny_root):
    seq = K.open_sequence(tiny_root, "00")
    sim = SynthSequence("tiny", "00", FRAMES, SEED)
    h, w = 64, 192

    def agreement(l2i: np.ndarray, i: int) -> tuple[float, int]:
        depth = sim.frame(i).depth
        uv, z = project_to_image(torch.from_numpy(seq.scan(i)[:, :3].astype(np.float64)), torch.from_numpy(l2i))
        u, v = uv[:, 0].round().long(), uv[:, 1].round().long()
        inside = (z > 0.5) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        rendered = torch.from_numpy(depth.astype(np.float64))[v[inside], u[inside]]
        seen = rendered > 0
        rel = (z[inside][seen] - rendered[seen]).abs() / rendered[seen]
        return float((rel < 0.03).double().mean()), int(seen.sum())

    for i in (4, 15):
        good, count = agreement(seq.calib.lidar_to_image2, i)
        assert count > 1000 and good > 0.9, (i, good, count)
    # a 2 degree error in the extrinsic is clearly visible
    yaw = np.radians(2.0)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0, 0], [np.sin(yaw), np.cos(yaw), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    bad, _ = agreement(seq.calib.P2 @ seq.calib.Tr @ Rz, 15)
    assert bad < good - 0.1


def _perturbation(translation: tuple[float, float, float], yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = translation
    return T


def test_ground_truth_motion_aligns_consecutive_scans(tiny_root):
    """Scan t moved by the ground-truth T_rel lies on the surface of scan t-1; 0.3 m / 1 deg off
    does not, and every single axis of the error is visible (forward included)."""
    seq = K.open_sequence(tiny_root, "01")
    T_rel = kitti_relative_lidar_poses(seq.poses, seq.calib.Tr)
    moving = [i for i in range(1, FRAMES) if np.linalg.norm(T_rel[i - 1][:3, 3]) > 0.3][::12]
    assert len(moving) >= 2, "the vehicle hardly moved"
    d = 0.3 / math.sqrt(3)
    for i in moving:
        dst, normals = _surface(seq.scan(i - 1))
        src = _surface(seq.scan(i))[0][::4]

        def residual(T: np.ndarray) -> torch.Tensor:  # per-point |n . (T p - q)|, clamped at 1 m
            return _point_to_plane(src, dst, normals, T).clamp(max=1.0)

        good = residual(T_rel[i - 1])
        assert good.median() < 0.03 and good.mean() < 0.04, (i, float(good.median()), float(good.mean()))
        wrong = residual(T_rel[i - 1] @ _perturbation((d, d, d), 1.0))
        assert wrong.mean() > 3 * good.mean(), (i, float(good.mean()), float(wrong.mean()))
        for axis in ((0.3, 0, 0), (0, 0.3, 0), (0, 0, 0.3)):
            assert residual(T_rel[i - 1] @ _perturbation(axis)).mean() > 1.25 * good.mean(), (i, axis)
        assert residual(T_rel[i - 1] @ _perturbation((0, 0, 0), 1.0)).mean() > 1.25 * good.mean()


@pytest.mark.slow
def test_structure_is_not_degenerate_icp_recovers_the_motion(tiny_root):
    """Classical point-to-plane ICP from identity tracks the sequence to a few cm; the 6x6
    information matrix of the alignment is well conditioned (no corridor-like degeneracy)."""
    seq = K.open_sequence(tiny_root, "00")
    T_rel = kitti_relative_lidar_poses(seq.poses, seq.calib.Tr)
    moving = [i for i in range(1, FRAMES) if np.linalg.norm(T_rel[i - 1][:3, 3]) > 0.5]
    assert len(moving) >= 2
    for i in moving[-2:]:
        dst, normals = _surface(seq.scan(i - 1))
        src = _surface(seq.scan(i))[0][::6]
        est = _icp(src, dst, normals)
        err = np.linalg.solve(T_rel[i - 1], est)
        angle = math.degrees(math.acos(min(1.0, (np.trace(err[:3, :3]) - 1) / 2)))
        assert np.linalg.norm(err[:3, 3]) < 0.05 and angle < 0.3, (i, err[:3, 3], angle)
        # information matrix at the solution, rotations scaled by 10 m to compare with translations
        p = transform_points(torch.from_numpy(T_rel[i - 1]), src)
        _, idx = _nearest(p, dst)
        n = normals[idx]
        J = torch.cat([torch.cross(p, n, dim=1) / 10.0, n], 1)
        eig = torch.linalg.eigvalsh(J.T @ J)
        assert eig[0] / eig[-1] > 1e-2, eig


def test_kitti_preset_scan_and_image_sizes():
    sim = SynthSequence("kitti", "02", 2, seed=1)
    frame = sim.frame(1)
    assert 100_000 <= len(frame.scan) <= 130_000
    rows, _ = cylindrical_pixels(torch.from_numpy(frame.scan[:, :3]), 64, 1800)
    per_beam = torch.bincount(rows, minlength=64)
    assert per_beam.min() > 300, per_beam  # all 64 beams present, each in its own row
    assert frame.image.shape == (376, 1241, 3) and frame.image.std() > 20


# ----------------------------------------------------------------------------- motion and world


def test_motion_is_realistic_and_varied():
    yaw_rates, speeds, tilts = [], [], []
    for seq in ("00", "01", "02"):
        sim = SynthSequence("tiny", seq, 600, seed=0)
        W = np.stack([sim.world_pose(i) for i in range(600)])
        rel = np.linalg.solve(W[:-1], W[1:])
        speeds.append(np.linalg.norm(rel[:, :3, 3], axis=1) / 0.1)
        yaw_rates.append(np.arctan2(rel[:, 1, 0], rel[:, 0, 0]) / 0.1)
        tilts.append(np.degrees(np.arccos(np.clip(W[:, 2, 2], -1, 1))))  # angle of the vehicle's up axis
        assert np.abs(rel[:, 1, 3]).max() < 0.2  # no side slip: motion is along the vehicle's x
    v, yaw, tilt = map(np.concatenate, (speeds, yaw_rates, tilts))
    assert v.max() < 15.5 and v.max() > 10.0 and (v < 0.3).any() and np.percentile(v, 50) > 3.0
    assert yaw.min() < -0.15 and yaw.max() > 0.15  # turns both ways
    assert 0.5 < tilt.max() < 6.0  # gentle relief: pitch/roll of a few degrees


def test_dynamic_objects_only_change_the_moving_vehicles():
    on = SynthSequence("tiny", "00", 40, SEED, dynamic_objects=True)
    off = SynthSequence("tiny", "00", 40, SEED, dynamic_objects=False)
    np.testing.assert_array_equal(on.world.mesh.tris, off.world.mesh.tris)
    assert len(off.traffic.speed) == 0 and len(on.traffic.speed) > 0
    differs = [i for i in range(0, 40, 4) if not np.array_equal(on.frame(i).scan, off.frame(i).scan)]
    assert differs, "no moving vehicle was ever seen"


def test_driving_lanes_are_free_of_obstacles():
    """Nothing at vehicle height (0.3-2 m over the ground) within 2.65 m of any road's centre
    line, i.e. over either lane of a 1.8 m-wide car; measured on the mesh, not on the ground map."""
    sim = SynthSequence("tiny", "01", 200, SEED)
    tris = sim.world.mesh.tris.astype(np.float64)
    ground = sim.world.terrain.height(tris[:, :, :2])  # (T, 3)
    height = tris[:, :, 2] - ground
    obstacle = (height.max(1) > 0.3) & (height.min(1) < 2.0)
    verts = torch.from_numpy(tris[obstacle][:, :, :2].reshape(-1, 2))
    centre = torch.from_numpy(np.concatenate([r.xy for r in sim.network.roads]))
    nearest = torch.cat([torch.cdist(v, centre).min(1).values for v in verts.split(4096)])
    assert obstacle.sum() > 1000 and float(nearest.min()) > 2.65


# ----------------------------------------------------------------------------- CLI, bench, errors


def test_cli_writes_a_dataset_and_bench_prints_json(tmp_path, capsys):
    out = tmp_path / "ds"
    assert cli.main(["synth", "--out", str(out), "--sequences", "04-05", "--frames", "3", "--no-progress"]) == 0
    assert K.list_sequences(out) == ["04", "05"] and len(K.open_sequence(out, "05")) == 3
    # --style overrides the id's style (05 is suburban by id): a different world
    assert (
        cli.main(
            [
                "synth",
                "--out",
                str(tmp_path / "u"),
                "--sequences",
                "05",
                "--frames",
                "3",
                "--style",
                "urban",
                "--no-progress",
            ]
        )
        == 0
    )
    assert not np.array_equal(K.open_sequence(tmp_path / "u", "05").scan(2), K.open_sequence(out, "05").scan(2))
    capsys.readouterr()
    assert cli.main(["bench", "synth", "--preset", "tiny", "--frames", "3"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames_per_s"] > 0 and result["image_size"] == [64, 192] and result["points_per_scan"] > 5000


def test_missing_embree_names_the_extra(monkeypatch):
    monkeypatch.setattr(raycast, "_EMBREE", {})
    monkeypatch.setitem(sys.modules, "embreex", None)
    mesh = boxes(np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1), 1, np.zeros(3))
    with pytest.raises(DVLO4DError, match=r"pip install dvlo4d\[synth\]"):
        raycast.RayCaster(mesh)


def test_unknown_preset_or_style_is_an_error():
    with pytest.raises(DVLO4DError, match="known: kitti, tiny"):
        SynthSequence("huge", "00", 1)
    with pytest.raises(DVLO4DError, match="known: urban, suburban, boulevard"):
        SynthSequence("tiny", "00", 1, style="rural")
