"""Argoverse-1 tracking reader/writer: PLY parsing, poses, calibration, camera synchronisation.

Expected values are computed here independently of the module (Rodrigues rotations, explicit
quaternion formulas, hand-built extrinsics), never by calling the module's helpers twice.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from dvlo4d.data import argoverse as A
from dvlo4d.data.kitti import decode_velodyne
from dvlo4d.errors import DataFormatError
from tests.helpers.argoverse_files import (
    CAMERAS,
    K_TEST,
    LOG_ID,
    N_SWEEPS,
    SWEEP_NS,
    T0,
    H,
    W,
    colour,
    image_times,
    write_log,
)


@pytest.fixture
def log(tmp_path) -> dict:
    return write_log(tmp_path / "val")


def open_log(info: dict, **kwargs) -> A.ArgoverseLog:
    return A.ArgoverseLog(info["folder"], cameras=[c[0] for c in CAMERAS], **kwargs)


# ----------------------------------------------------------------------------- PLY


def test_ply_binary_round_trip_has_argoverse_layout(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(123, 4)).astype(np.float32)
    lasers = rng.integers(0, 32, 123).astype(np.float32)
    path = tmp_path / "PC_1.ply"
    A.write_ply(path, pts, lasers)
    assert np.array_equal(A.read_ply(path), pts) and A.read_ply(path).dtype == np.float32
    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 123\nproperty float x\nproperty float y\n"
        b"property float z\nproperty float intensity\nproperty float laser_number\nend_header\n"
    )
    raw = path.read_bytes()
    assert raw.startswith(header) and len(raw) == len(header) + 123 * 5 * 4
    body = np.frombuffer(raw[len(header) :], "<f4").reshape(123, 5)
    assert np.array_equal(body[:, :4], pts) and np.array_equal(body[:, 4], lasers)


def test_ply_ascii_hand_written(tmp_path):
    path = tmp_path / "a.ply"
    path.write_text(
        "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nelement vertex 3\r\nproperty float x\r\n"
        "property float y\r\nproperty float z\r\nproperty uchar laser_number\r\nproperty float intensity\r\n"
        "element face 0\r\nproperty list uchar int vertex_indices\r\nend_header\r\n"
        "1.5 -2 3e1 7 0.25\r\n0 0 0 0 0\r\n-4.75 5.5 6 31 255\r\n"
    )
    expected = np.array([[1.5, -2, 30, 0.25], [0, 0, 0, 0], [-4.75, 5.5, 6, 255]], np.float32)
    assert np.array_equal(A.read_ply(path), expected)


def test_ply_reordered_double_and_extra_properties(tmp_path):
    dtype = np.dtype(
        [
            ("intensity", "<f8"),
            ("ring", "<u2"),
            ("z", "<f8"),
            ("laser_number", "u1"),
            ("x", "<f8"),
            ("y", "<f8"),
            ("t", "<i4"),
        ]
    )
    rec = np.zeros(4, dtype)
    rec["x"], rec["y"], rec["z"] = [1, 2, 3, 4], [-1, -2, -3, -4], [0.5, 0.25, 0.125, 8]
    rec["intensity"], rec["ring"], rec["laser_number"], rec["t"] = [9, 8, 7, 6], 65535, 3, -5
    types = {"<f8": "double", "<u2": "ushort", "|u1": "uchar", "<i4": "int"}
    props = "".join(f"property {types[rec.dtype[n].str]} {n}\n" for n in rec.dtype.names)
    path = tmp_path / "b.ply"
    path.write_bytes(
        f"ply\nformat binary_little_endian 1.0\nelement vertex 4\n{props}end_header\n".encode() + rec.tobytes()
    )
    got = A.read_ply(path)
    expected = np.stack([rec["x"], rec["y"], rec["z"], rec["intensity"]], 1).astype(np.float32)
    assert np.array_equal(got, expected)
    path.write_bytes(
        f"ply\nformat binary_big_endian 1.0\nelement vertex 4\n{props}end_header\n".encode()
        + rec.astype(rec.dtype.newbyteorder(">")).tobytes()
    )
    assert np.array_equal(A.read_ply(path), expected)
    # no intensity property: intensity reads as 0
    path.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double z\n"
        b"property double x\nproperty double y\nend_header\n" + np.arange(6, dtype="<f8").tobytes()
    )
    assert np.array_equal(A.read_ply(path), np.array([[1, 2, 0, 0], [4, 5, 3, 0]], np.float32))


def test_ply_truncated_and_nan_errors_name_the_file(tmp_path):
    path = tmp_path / "PC_7.ply"
    A.write_ply(path, np.ones((10, 4), np.float32))
    path.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(DataFormatError, match=r"10 vertices x 20 bytes = 200 bytes.*has 193") as e:
        A.read_ply(path)
    assert e.value.path == str(path) and str(e.value).startswith(str(path))
    pts = np.zeros((5, 4), np.float32)
    pts[3, 1] = np.nan
    A.write_ply(path, pts)
    with pytest.raises(DataFormatError, match="1 point.*NaN or Inf.*index 3"):
        A.read_ply(path)


# ----------------------------------------------------------------------------- log: sweeps, poses


def test_log_basics_and_scan_bytes_decode_as_kitti(log):
    src = open_log(log)
    assert len(src) == N_SWEEPS and src.log_id == LOG_ID and src.seq == LOG_ID and src.labeled
    assert src.timestamps.dtype == np.int64 and np.array_equal(src.timestamps, log["sweep_times"])
    assert np.array_equal(src.lidar_to_reference, np.eye(4))
    assert [c.name for c in src.cameras] == [c[0] for c in CAMERAS]
    assert A.ArgoverseLog(log["folder"], seq="seq-7", cameras=["ring_side_left"]).seq == "seq-7"
    with pytest.raises(ValueError, match="must match"):
        A.ArgoverseLog(log["folder"], seq="bad_id", cameras=["ring_side_left"])
    for k in range(N_SWEEPS):
        assert src.scan_path(k).name == f"PC_{log['sweep_times'][k]}.ply"
        assert np.array_equal(src.scan(k), log["scans"][k])
        assert np.array_equal(decode_velodyne(src.scan_bytes(k)), log["scans"][k])


def test_poses_and_relative_poses_match_independent_rotations(log):
    src = open_log(log)
    P = log["poses"]
    assert src.poses.shape == (N_SWEEPS, 4, 4)
    np.testing.assert_allclose(src.poses, P, rtol=0, atol=1e-12)
    # the file stores the scalar-first quaternion (w, x, y, z) of the rotation
    stored = json.loads((log["folder"] / f"poses/city_SE3_egovehicle_{T0 + SWEEP_NS}.json").read_text())
    np.testing.assert_allclose(stored["rotation"], log["quats"][1], atol=1e-14)
    np.testing.assert_allclose(stored["translation"], P[1, :3, 3], atol=1e-12)
    rel = src.relative_poses(0, N_SWEEPS)
    assert rel.shape == (N_SWEEPS - 1, 4, 4) and rel.dtype == np.float64
    for t in range(1, N_SWEEPS):
        np.testing.assert_allclose(rel[t - 1], np.linalg.inv(P[t - 1]) @ P[t], atol=1e-9)
    acc = np.eye(4)
    for t in range(1, N_SWEEPS):
        acc = acc @ rel[t - 1]
        np.testing.assert_allclose(acc, np.linalg.inv(P[0]) @ P[t], atol=1e-9)
    assert src.relative_poses(2, 4).shape == (1, 4, 4)


def test_read_pose_of_hand_written_json(tmp_path):
    path = tmp_path / "city_SE3_egovehicle_1.json"
    yaw = 0.7  # about z: q = (cos(yaw/2), 0, 0, sin(yaw/2))
    path.write_text(json.dumps({"rotation": [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)], "translation": [1, 2, 3]}))
    expected = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0, 1], [math.sin(yaw), math.cos(yaw), 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]]
    )
    np.testing.assert_allclose(A.read_pose(path), expected, atol=1e-15)
    path.write_text(json.dumps({"rotation": [1, 0, 0], "translation": [1, 2, 3]}))
    with pytest.raises(DataFormatError, match="rotation: expected 4 finite numbers"):
        A.read_pose(path)


def test_unlabeled_log(tmp_path):
    info = write_log(tmp_path / "test", labeled=False)
    src = open_log(info)
    assert not src.labeled and src.poses is None and not (info["folder"] / "poses").exists()
    with pytest.raises(DataFormatError, match="unlabeled"):
        src.relative_poses(0, 2)


def test_missing_pose_file_is_named(log):
    missing = log["folder"] / f"poses/city_SE3_egovehicle_{T0 + 3 * SWEEP_NS}.json"
    missing.unlink()
    with pytest.raises(DataFormatError) as e:
        open_log(log)
    assert e.value.path == str(missing) and "missing" in str(e.value)


def test_empty_lidar_folder_is_an_error(log):
    for p in (log["folder"] / "lidar").iterdir():
        p.unlink()
    with pytest.raises(DataFormatError, match="no sweeps") as e:
        open_log(log)
    assert e.value.path == str(log["folder"] / "lidar")


# ----------------------------------------------------------------------------- calibration


def test_calibration_json_round_trip_uses_argoverse_keys(log):
    path = log["folder"] / "vehicle_calibration_info.json"
    data = json.loads(path.read_text())
    entry = data["camera_data_"][1]
    assert entry["key"] == "image_raw_ring_side_left"
    value = entry["value"]
    assert (value["focal_length_x_px_"], value["focal_length_y_px_"]) == (50.0, 52.0)
    assert (value["focal_center_x_px_"], value["focal_center_y_px_"], value["skew_"]) == (31.5, 23.5, 0.25)
    assert value["distortion_coefficients_"] == [0.0, 0.0, 0.0]
    # vehicle_SE3_camera_ is camera -> ego: translation is the camera position in the ego frame
    np.testing.assert_allclose(value["vehicle_SE3_camera_"]["translation"], CAMERAS[1][2], atol=1e-12)
    q = value["vehicle_SE3_camera_"]["rotation"]["coefficients"]
    assert len(q) == 4 and abs(np.linalg.norm(q) - 1) < 1e-12
    calibs = A.read_vehicle_calibration(path)
    assert sorted(calibs) == sorted(c[0] for c in CAMERAS)
    for expected in log["calibs"]:
        got = calibs[expected.name]
        assert got.K.dtype == np.float64 and np.array_equal(got.K, K_TEST)
        np.testing.assert_allclose(got.camera_SE3_ego, expected.camera_SE3_ego, atol=1e-12)


@pytest.mark.parametrize("cam", range(len(CAMERAS)))
def test_projection_of_point_in_front_hits_principal_point(log, cam):
    name, yaw, position = CAMERAS[cam]
    model = open_log(log).cameras[cam]
    calib = A.read_vehicle_calibration(log["folder"] / "vehicle_calibration_info.json")[name]
    assert model.name == name and np.array_equal(model.lidar_to_image, calib.lidar_to_image)
    assert model.lidar_to_image.shape == (3, 4)
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    ahead = np.append(np.asarray(position) + 10 * forward, 1.0)
    uvw = model.lidar_to_image @ ahead
    np.testing.assert_allclose(uvw[2], 10.0, atol=1e-9)
    np.testing.assert_allclose(uvw[:2] / uvw[2], [31.5, 23.5], atol=1e-9)
    # 1 m to the camera's right and 0.5 m up: u = cx + fx * 0.1 + skew * (-0.05), v = cy - fy * 0.05
    off = np.append(np.asarray(position) + 10 * forward + np.array([math.sin(yaw), -math.cos(yaw), 0.5]), 1.0)
    uvw = model.lidar_to_image @ off
    np.testing.assert_allclose(uvw[:2] / uvw[2], [31.5 + 5.0 - 0.0125, 23.5 - 2.6], atol=1e-9)
    behind = np.append(np.asarray(position) - 5 * forward, 1.0)
    assert (model.lidar_to_image @ behind)[2] == pytest.approx(-5.0)


def test_missing_calibration_key_is_named(log):
    with pytest.raises(DataFormatError, match="'image_raw_ring_rear_left'") as e:
        A.ArgoverseLog(log["folder"], cameras=["ring_front_center", "ring_rear_left"])
    assert e.value.path == str(log["folder"] / "vehicle_calibration_info.json")


# ----------------------------------------------------------------------------- camera synchronisation


def test_nearest_timestamp_image_is_chosen(log):
    src = open_log(log)
    for c, (name, _, _) in enumerate(CAMERAS):
        times = image_times(c)
        assert src.image_timestamps(c).dtype == np.int64 and np.array_equal(src.image_timestamps(c), times)
        for k in range(N_SWEEPS):
            expected = log["folder"] / name / f"{name}_{times[3 * k + 1]}.jpg"
            assert src.image_path(k, c) == expected and src.image_file(k, c) == expected
            img = src.image(k, c)
            assert img.shape == (H, W, 3) and img.dtype == np.uint8
            assert abs(float(img.mean()) - colour(c, 3 * k + 1)) < 3
    with pytest.raises(IndexError):
        src.image_path(0, len(CAMERAS))


def test_sync_offset_beyond_limit_is_an_error(log):
    name, c, k = "ring_side_left", 1, 2
    times = image_times(c)
    (log["folder"] / name / f"{name}_{times[3 * k + 1]}.jpg").unlink()
    sweep = int(log["sweep_times"][k])
    offset_ms = min(abs(int(times[3 * k]) - sweep), abs(int(times[3 * k + 2]) - sweep)) / 1e6
    assert 20 < offset_ms < 50
    assert open_log(log).image_path(k, c).name != f"{name}_{times[3 * k + 1]}.jpg"  # 50 ms default: accepted
    with pytest.raises(DataFormatError) as e:
        open_log(log, max_sync_offset_ms=20)
    msg = str(e.value)
    assert e.value.path == str(log["folder"] / name)
    assert f"sweep {k} (PC_{sweep}.ply)" in msg and f"{offset_ms:.3f} ms" in msg


# ----------------------------------------------------------------------------- splits


def test_split_dirs_and_list_logs(tmp_path):
    root = tmp_path / "av1"
    tracking = root / "argoverse-tracking"
    for split, log_id in [("train2", "c-log"), ("train1", "b-log"), ("train1", "a-log"), ("val", "z"), ("val", "y")]:
        (tracking / split / log_id).mkdir(parents=True)
    assert A.split_dirs(root, "train") == [tracking / "train1", tracking / "train2"]
    assert [p.name for p in A.list_logs(root, "train")] == ["a-log", "b-log", "c-log"]
    assert A.list_logs(root, "val") == [tracking / "val" / "y", tracking / "val" / "z"]
    assert A.list_logs(tracking, "val") == [tracking / "val" / "y", tracking / "val" / "z"]
    with pytest.raises(DataFormatError, match="'test'") as e:
        A.split_dirs(root, "test")
    assert e.value.path == str(root)


def test_logs_of_a_split_open(tmp_path):
    write_log(tmp_path / "val", log_id="bbbb-2")
    write_log(tmp_path / "val", log_id="aaaa-1", labeled=False)
    logs = [
        A.ArgoverseLog(p, seq=f"{i:02d}", cameras=["ring_front_center"])
        for i, p in enumerate(A.list_logs(tmp_path, "val"))
    ]
    assert [(s.seq, s.log_id, s.labeled) for s in logs] == [("00", "aaaa-1", False), ("01", "bbbb-2", True)]
    shutil.rmtree(tmp_path / "val" / "aaaa-1" / "ring_front_center")
    with pytest.raises(DataFormatError, match="camera folder not found"):
        A.ArgoverseLog(tmp_path / "val" / "aaaa-1", cameras=["ring_front_center"])
