"""The synthetic multi-camera rig (``ring-tiny``, ``ring``) and its Argoverse-1 tracking layout:
the log reads back with :class:`dvlo4d.data.argoverse.ArgoverseLog`, every camera agrees with
the LiDAR, neighbouring cameras overlap, the ring sees all around, and runs are deterministic."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")

from dvlo4d import cli  # noqa: E402
from dvlo4d.data.argoverse import RING_CAMERAS, ArgoverseLog, list_logs  # noqa: E402
from dvlo4d.data.synth import SynthSequence, argoverse_log_id, generate_dataset, get_preset  # noqa: E402
from dvlo4d.data.synth.generate import ARGOVERSE_EPOCH_NS, IMAGE_JITTER_NS  # noqa: E402
from dvlo4d.errors import DVLO4DError  # noqa: E402

SEED, FRAMES, SEQ = 3, 4, "00"
W, H = 96, 60


@pytest.fixture(scope="module")
def ring_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ring")
    folders = generate_dataset(root, "ring-tiny", [SEQ], FRAMES, SEED, layout="argoverse", split="val")
    assert folders == [root / "val" / f"synth-{SEED}-{SEQ}"]
    return root


@pytest.fixture(scope="module")
def log(ring_root) -> ArgoverseLog:
    # the ring-camera sync rule of argoverse-api: an image within half a camera period (16.7 ms)
    return ArgoverseLog(ring_root / "val" / argoverse_log_id(SEED, SEQ), cameras=RING_CAMERAS, max_sync_offset_ms=16.7)


@pytest.fixture(scope="module")
def sim() -> SynthSequence:
    return SynthSequence("ring-tiny", SEQ, FRAMES, SEED)


@pytest.fixture(scope="module")
def frames(sim) -> list:
    return [sim.frame(i) for i in range(FRAMES)]


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _project(points: np.ndarray, l2i: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel column, row (rounded), depth and inside-the-image mask of (N, 3) points."""
    uvz = np.column_stack([points, np.ones(len(points))]) @ l2i.T
    z = uvz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = np.round(uvz[:, 0] / z), np.round(uvz[:, 1] / z)
    inside = (z > 0.5) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return np.where(inside, u, 0).astype(int), np.where(inside, v, 0).astype(int), z, inside


# ----------------------------------------------------------------------------- layout


def test_log_reads_back_with_the_argoverse_reader(ring_root, log, sim, frames):
    assert list_logs(ring_root, "val") == [ring_root / "val" / "synth-3-00"]
    folder = log.folder
    assert len(log) == FRAMES and log.labeled
    assert len(list((folder / "lidar").glob("PC_*.ply"))) == FRAMES
    assert len(list((folder / "poses").glob("city_SE3_egovehicle_*.json"))) == FRAMES
    # sweeps at 10 Hz from a realistic epoch; exactly the generator's scans (ego frame = LiDAR frame)
    stamps = np.array([sim.sweep_timestamp_ns(i) for i in range(FRAMES)], np.int64)
    np.testing.assert_array_equal(log.timestamps, stamps)
    assert stamps[0] > ARGOVERSE_EPOCH_NS and np.all(np.diff(stamps) == 100_000_000)
    for i in range(FRAMES):
        np.testing.assert_array_equal(log.scan(i), frames[i].scan)
    # poses: city_SE3_ego = the LiDAR's world pose; relative poses = the generator's
    np.testing.assert_allclose(log.poses, np.stack([sim.world_pose(i) for i in range(FRAMES)]), atol=1e-9)
    P = np.stack([sim.lidar_pose(i) for i in range(FRAMES)])
    np.testing.assert_allclose(log.relative_poses(0, FRAMES), np.linalg.solve(P[:-1], P[1:]), atol=1e-9)
    # one image per sweep and camera, a few ms off the sweep, the calibration as rendered
    assert [c.name for c in log.camera_calibs] == list(RING_CAMERAS) == [c.name for c in sim.cameras]
    for c, (calib, cam) in enumerate(zip(log.camera_calibs, sim.cameras)):
        assert len(list((folder / calib.name).glob(f"{calib.name}_*.jpg"))) == FRAMES
        offsets = log.image_timestamps(c) - stamps
        assert np.abs(offsets).max() <= IMAGE_JITTER_NS and len(set(offsets.tolist())) > 1
        np.testing.assert_allclose(calib.K, cam.K, atol=1e-9)
        np.testing.assert_allclose(calib.camera_SE3_ego, cam.camera_SE3_lidar, atol=1e-9)
        image = log.image(2, c)
        assert image.shape == (H, W, 3) and image.dtype == np.uint8 and image.std() > 10
        assert np.abs(image.astype(float) - frames[2].images[calib.name]).mean() < 6  # JPEG of the render


# ----------------------------------------------------------------------------- cameras agree with the LiDAR


def _agreement(points: np.ndarray, l2i: np.ndarray, depth: np.ndarray) -> tuple[float, int]:
    """Fraction of the points projected inside the image whose depth is within 3 % of the
    rendered depth, and their number. The render is sampled at the sub-pixel projection by
    bilinear interpolation of the inverse depth of the 4 neighbouring pixel centres (exact on a
    plane; nearest-pixel sampling would be off by several % on the ground at grazing angles with
    pixels this coarse); points next to a sky pixel are left out."""
    uvz = np.column_stack([points, np.ones(len(points))]) @ l2i.T
    z = uvz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvz[:, 0] / z, uvz[:, 1] / z
    inside = (z > 0.5) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u, v, z = u[inside], v[inside], z[inside]
    u0, v0 = np.minimum(u.astype(int), W - 2), np.minimum(v.astype(int), H - 2)
    a, b = u - u0, v - v0
    d = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]]).astype(np.float64)
    seen = (d > 0).all(0)
    weights = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b])
    rendered = 1.0 / (weights[:, seen] / d[:, seen]).sum(0)
    rel = np.abs(z[seen] - rendered) / rendered
    return float((rel < 0.03).mean()), int(seen.sum())


def test_every_camera_agrees_with_the_lidar(log, frames):
    """The LiDAR points projected by each camera's ``lidar_to_image`` (as read back from the log)
    land on the rendered surface of that camera for most points; a 1 degree pitch error of the
    extrinsic is clearly worse in every camera."""
    pitch = math.radians(1.0)
    Ry = np.eye(4)
    Ry[0, 0], Ry[0, 2], Ry[2, 0], Ry[2, 2] = math.cos(pitch), math.sin(pitch), -math.sin(pitch), math.cos(pitch)
    for i in (1, 3):
        points = log.scan(i)[:, :3].astype(np.float64)
        scores = []
        for calib in log.camera_calibs:
            depth = frames[i].depths[calib.name]
            assert depth.shape == (H, W) and (depth > 0).mean() > 0.3
            good, count = _agreement(points, calib.lidar_to_image, depth)
            assert count > 1000 and good > 0.85, (i, calib.name, good, count)
            bad, _ = _agreement(points, calib.lidar_to_image @ Ry, depth)
            assert bad < good - 0.1, (i, calib.name, good, bad)
            scores.append(good)
        assert np.mean(scores) > 0.92, scores


def test_neighbouring_cameras_overlap_and_the_ring_sees_all_around(log):
    points = log.scan(2)[:, :3].astype(np.float64)
    visible = np.stack([_project(points, c.lidar_to_image)[3] for c in log.camera_calibs])  # (7, N)
    per_point = visible.sum(0)
    assert (per_point >= 2).sum() > 100  # seen by two cameras at the edges of their images
    names = [c.name for c in log.camera_calibs]
    for a, b in (
        ("ring_front_center", "ring_front_left"),
        ("ring_side_left", "ring_rear_left"),
        ("ring_rear_left", "ring_rear_right"),
        ("ring_side_right", "ring_rear_right"),
    ):
        assert (visible[names.index(a)] & visible[names.index(b)]).any(), (a, b)
    # together the cameras see the points all around: every 10 degree azimuth sector, and almost all points
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0])) % 360
    sectors = np.unique((azimuth[per_point > 0] // 10).astype(int))
    assert len(sectors) == 36, sorted(set(range(36)) - set(sectors.tolist()))
    assert (per_point > 0).mean() > 0.95


# ----------------------------------------------------------------------------- determinism, rig, errors, CLI


def test_same_seed_gives_identical_files_and_logs_have_their_own_seed(ring_root, tmp_path):
    first = _files(ring_root / "val" / "synth-3-00")
    assert sum(name.endswith(".jpg") for name in first) == 7 * FRAMES
    generate_dataset(tmp_path / "a", "ring-tiny", ["01", SEQ], FRAMES, SEED, layout="argoverse", split="val")
    assert _files(tmp_path / "a" / "val" / "synth-3-00") == first  # same bytes, JPEGs included
    other = generate_dataset(tmp_path / "b", "ring-tiny", [SEQ], FRAMES, SEED + 1, layout="argoverse")[0]
    assert other.name == "synth-4-00"
    a = ArgoverseLog(ring_root / "val" / "synth-3-00", cameras=RING_CAMERAS[:1])
    b = ArgoverseLog(other, cameras=RING_CAMERAS[:1])
    assert a.timestamps[0] != b.timestamps[0] and not np.array_equal(a.image(1, 0), b.image(1, 0))


@pytest.mark.parametrize("name", ["ring-tiny", "ring"])
def test_ring_rig_is_argoverse_like(name):
    rig = get_preset(name).rig
    assert [c.name for c in rig] == list(RING_CAMERAS)
    yaws = {c.name: c.yaw_deg for c in rig}
    assert yaws["ring_front_center"] == 0 and 40 <= yaws["ring_front_left"] == -yaws["ring_front_right"] <= 50
    assert 85 <= yaws["ring_side_left"] == -yaws["ring_side_right"] <= 100
    assert 140 <= yaws["ring_rear_left"] == -yaws["ring_rear_right"] <= 160
    covered = np.zeros(360, bool)
    for cam in rig:
        assert 60 <= cam.hfov_deg <= 70 and np.linalg.norm(cam.mount) < 0.5
        T = cam.camera_SE3_lidar
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(T[:3, :3]), 1.0, atol=1e-12)
        a, p = math.radians(cam.yaw_deg), math.radians(cam.pitch_deg)
        assert 0 <= cam.pitch_deg <= 5  # level or tilted a little down
        np.testing.assert_allclose(
            T[2, :3], [math.cos(a) * math.cos(p), math.sin(a) * math.cos(p), -math.sin(p)], atol=1e-12
        )  # optical axis
        np.testing.assert_allclose(T[0, :3], [math.sin(a), -math.cos(a), 0.0], atol=1e-12)  # image right: level
        assert T[1, 2] < -0.99  # image down ~ LiDAR -z
        np.testing.assert_allclose(-T[:3, :3].T @ T[:3, 3], cam.mount, atol=1e-12)
        edges = cam.yaw_deg + np.linspace(-cam.hfov_deg / 2, cam.hfov_deg / 2, 200)
        covered[np.floor(edges % 360).astype(int) % 360] = True
    assert covered.all()
    width = {"ring-tiny": 96, "ring": 480}[name]
    assert {(c.width, c.height) for c in rig} == {(width, width * 5 // 8)}


def test_layout_and_preset_must_match(tmp_path):
    with pytest.raises(DVLO4DError, match="ring-tiny.*7 cameras.*argoverse"):
        generate_dataset(tmp_path, "ring-tiny", ["00"], 2, layout="kitti")
    with pytest.raises(DVLO4DError, match="multi-camera"):
        generate_dataset(tmp_path, "tiny", ["00"], 2, layout="argoverse")
    with pytest.raises(DVLO4DError, match="unknown synth layout"):
        generate_dataset(tmp_path, "ring-tiny", ["00"], 2, layout="nuscenes")
    with pytest.raises(DVLO4DError, match="KITTI layout"):
        SynthSequence("ring-tiny", "00", 2).write(tmp_path)
    with pytest.raises(DVLO4DError, match="multi-camera: ring, ring-tiny"):
        get_preset("ring-huge")
    assert not any(tmp_path.iterdir())


def test_cli_writes_an_argoverse_log(tmp_path, capsys):
    out = tmp_path / "av"
    assert (
        cli.main(
            [
                "synth",
                "--out",
                str(out),
                "--preset",
                "ring-tiny",
                "--sequences",
                "07",
                "--frames",
                "2",
                "--split",
                "train1",
                "--seed",
                "9",
                "--no-progress",
            ]
        )
        == 0
    )
    assert capsys.readouterr().out.strip() == str(out / "train1" / "synth-9-07")
    assert list_logs(out, "train") == [out / "train1" / "synth-9-07"]
    log = ArgoverseLog(out / "train1" / "synth-9-07")
    assert len(log) == 2 and len(log.camera_calibs) == 7
    assert (
        cli.main(
            [
                "synth",
                "--out",
                str(tmp_path / "k"),
                "--preset",
                "ring-tiny",
                "--layout",
                "kitti",
                "--frames",
                "2",
                "--no-progress",
            ]
        )
        == 2
    )
    assert "KITTI layout holds one image_2" in capsys.readouterr().err
