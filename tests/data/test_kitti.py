"""KITTI odometry reader/writer: exact round trips and errors that name the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from dvlo4d.data import kitti as K
from dvlo4d.errors import DataFormatError
from tests.helpers.paths import KITTI_TR_04_10


def make_calib() -> K.KittiCalib:
    P = np.array([[7.188560e02, 0, 6.071928e02, 0], [0, 7.188560e02, 1.852157e02, 0], [0, 0, 1, 0]])
    P2 = P.copy()
    P2[:, 3] = [4.538225e01, -1.130887e-01, 3.779761e-03]
    return K.KittiCalib(P, P + 1e-3, P2, P2 * 1.0001, KITTI_TR_04_10.copy())


def write_small_sequence(root: Path, seq: str = "00", n: int = 4, labeled: bool = True, seed: int = 0):
    rng = np.random.default_rng(seed)
    scans = [rng.normal(size=(50 + i, 4)).astype(np.float32) for i in range(n)]
    images = [rng.integers(0, 256, size=(6, 9, 3), dtype=np.uint8) for _ in range(n)]
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(n, 3)) * 10
    times = np.arange(n) * 0.1036576 + 1e-7
    with K.KittiSequenceWriter(root, seq, make_calib(), labeled=labeled) as w:
        for i in range(n):
            w.add_frame(scans[i], images[i], poses[i] if labeled else None, times[i])
    return scans, images, poses, times


def test_writer_reader_round_trip_is_exact(tmp_path):
    scans, images, poses, times = write_small_sequence(tmp_path)
    assert K.list_sequences(tmp_path) == ["00"]
    seq = K.open_sequence(tmp_path, "00")
    assert len(seq) == 4 and seq.labeled and seq.has_images
    for i in range(4):
        assert np.array_equal(seq.scan(i), scans[i]) and seq.scan(i).dtype == np.float32
        assert np.array_equal(seq.image(i), images[i]) and seq.image(i).dtype == np.uint8
    assert np.array_equal(seq.poses, poses)
    assert np.array_equal(seq.times, times)
    calib = make_calib()
    for key in K.CALIB_KEYS:
        assert np.array_equal(getattr(seq.calib, key), getattr(calib, key))
    assert np.allclose(seq.calib.lidar_to_image2, calib.P2 @ calib.Tr)
    # the velodyne file is the raw float32 stream KITTI uses
    assert seq.scan_path(1).read_bytes() == scans[1].astype("<f4").tobytes()


def test_files_look_like_kitti(tmp_path):
    write_small_sequence(tmp_path)
    line = (tmp_path / "sequences/00/calib.txt").read_text().splitlines()[4]
    assert line.startswith("Tr: ") and len(line.split()) == 13
    first = (tmp_path / "poses/00.txt").read_text().splitlines()[0].split()
    assert len(first) == 12 and all("e" in v for v in first)
    assert sorted(p.name for p in (tmp_path / "sequences/00/velodyne").iterdir())[0] == "000000.bin"


def test_unlabeled_sequence(tmp_path):
    write_small_sequence(tmp_path, seq="11", labeled=False)
    seq = K.open_sequence(tmp_path, "11")
    assert not seq.labeled and seq.poses is None and len(seq) == 4


def test_reads_real_kitti_poses(kitti_fixture):
    C = K.read_poses(kitti_fixture / "poses" / "10.txt")
    assert C.shape == (1201, 4, 4) and np.allclose(C[:, 3], [0, 0, 0, 1])
    first = (kitti_fixture / "poses" / "10.txt").read_text().split("\n")[5].split()
    assert np.allclose(C[5, :3].reshape(-1), [float(v) for v in first])


def test_parse_sequence_list():
    assert K.parse_sequence_list("00-03,07") == ["00", "01", "02", "03", "07"]
    assert K.parse_sequence_list("9,10") == ["09", "10"]
    with pytest.raises(ValueError):
        K.parse_sequence_list("05-02")


# ----------------------------------------------------------------------------- bad input


def expect_error(path: Path, fragment: str, fn, *args):
    with pytest.raises(DataFormatError) as info:
        fn(*args)
    assert str(path) in str(info.value), info.value
    assert fragment in str(info.value), info.value
    assert info.value.path == str(path)


def test_truncated_and_empty_scan(tmp_path):
    bad = tmp_path / "000000.bin"
    bad.write_bytes(np.zeros(10, np.float32).tobytes()[:-2])
    expect_error(bad, "not a multiple of 16", K.read_velodyne, bad)
    bad.write_bytes(b"")
    expect_error(bad, "empty scan", K.read_velodyne, bad)


def test_nan_in_scan(tmp_path):
    pts = np.ones((5, 4), np.float32)
    pts[3, 1] = np.nan
    bad = tmp_path / "000001.bin"
    K.write_velodyne(bad, pts)
    expect_error(bad, "NaN or Inf, first at index 3", K.read_velodyne, bad)
    pts[3, 1] = np.inf
    K.write_velodyne(bad, pts)
    expect_error(bad, "NaN or Inf", K.read_velodyne, bad)


def test_bad_pose_lines(tmp_path):
    f = tmp_path / "00.txt"
    f.write_text(" ".join(["1"] * 12) + "\n" + " ".join(["1"] * 11) + "\n")
    expect_error(f, "line 2: expected 12 values, got 11", K.read_poses, f)
    f.write_text(" ".join(["1"] * 11 + ["nan"]) + "\n")
    expect_error(f, "line 1: contains NaN or Inf", K.read_poses, f)
    f.write_text(" ".join(["1"] * 11 + ["abc"]) + "\n")
    expect_error(f, "line 1: not a list of numbers", K.read_poses, f)


def test_calib_errors(tmp_path):
    write_small_sequence(tmp_path)
    calib = tmp_path / "sequences/00/calib.txt"
    lines = calib.read_text().splitlines()
    calib.write_text("\n".join(lines[:4]) + "\n")
    expect_error(calib, "image zip", K.read_calib, calib)
    expect_error(calib, "missing calib key 'Tr'", K.open_sequence, tmp_path, "00")
    calib.write_text("\n".join(lines[1:]) + "\n")
    expect_error(calib, "missing calib key(s) P0", K.read_calib, calib)


def test_frame_count_mismatch(tmp_path):
    write_small_sequence(tmp_path)
    folder = tmp_path / "sequences/00"
    (folder / "image_2/000003.png").unlink()
    expect_error(folder, "frame counts disagree", K.open_sequence, tmp_path, "00")
    with pytest.raises(DataFormatError, match="image_2/ has 3"):
        K.open_sequence(tmp_path, "00")


def test_pose_count_mismatch(tmp_path):
    write_small_sequence(tmp_path)
    poses = tmp_path / "poses/00.txt"
    poses.write_text("".join(poses.read_text().splitlines(keepends=True)[:3]))
    with pytest.raises(DataFormatError, match=r"poses/00.txt has 3"):
        K.open_sequence(tmp_path, "00")


def test_unreadable_png(tmp_path):
    write_small_sequence(tmp_path)
    png = tmp_path / "sequences/00/image_2/000002.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    seq = K.open_sequence(tmp_path, "00")
    expect_error(png, "unreadable image", seq.image, 2)


def test_missing_folders(tmp_path):
    expect_error(tmp_path / "sequences", "not a KITTI odometry root", K.list_sequences, tmp_path)
    write_small_sequence(tmp_path)
    shutil.rmtree(tmp_path / "sequences/00/velodyne")
    expect_error(tmp_path / "sequences/00/velodyne", "velodyne folder not found", K.open_sequence, tmp_path, "00")
