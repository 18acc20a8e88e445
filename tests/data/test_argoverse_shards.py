"""Argoverse logs -> multi-camera clip shards -> transforms: round trips against the logs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from dvlo4d.data import argoverse as A
from dvlo4d.data import shards as S
from dvlo4d.data.transforms import ClipTransform, image_scale_matrix
from dvlo4d.errors import ConfigError
from dvlo4d.projection import project_to_image
from tests.helpers.argoverse_files import CAMERAS, N_SWEEPS, write_log

NAMES = [c[0] for c in CAMERAS]
LOG_IDS = ("b1f0e2a4-0000-3000-8000-000000000002", "a0f0e2a4-0000-3000-8000-000000000001")


@pytest.fixture
def argo_root(tmp_path):
    """Two labeled logs in ROOT/val (ids chosen so the sorted order differs from the write order)."""
    root = tmp_path / "argoverse-tracking"
    logs = {log_id: write_log(root / "val", log_id) for log_id in LOG_IDS}
    return root, logs


def write(root, out, kind="sequences", clip_len=2, **kw) -> dict:
    cfg = S.WriteConfig(
        str(root), [], str(out), clip_len, kind=kind, dataset="argoverse", split="val", cameras=NAMES, **kw
    )
    return S.write_shards(cfg, progress=False, log=lambda m: None)


def test_logs_are_indexed_in_log_id_order_and_recorded(argo_root, tmp_path):
    root, logs = argo_root
    manifest = write(root, tmp_path / "val")
    first, second = sorted(LOG_IDS)
    seqs = manifest["sequences"]
    assert sorted(seqs) == ["00", "01"]
    assert seqs["00"]["source"].endswith(first) and seqs["01"]["source"].endswith(second)
    assert [c["name"] for c in seqs["00"]["cameras"]] == NAMES and all(
        c["image_ext"] == "jpg" for c in seqs["00"]["cameras"]
    )
    assert np.array_equal(np.asarray(seqs["00"]["Tr"]), np.eye(4))
    assert manifest["created"]["dataset"] == "argoverse" and manifest["created"]["cameras"] == NAMES
    # a multi-camera clip: camera 0 keeps the single-camera member name, the others are cam<k>
    suffixes = [m[0] for m in manifest["clips"][0]["members"]]
    assert suffixes[:5] == ["meta.json", "000.bin", "000.jpg", "000.cam1.jpg", "000.cam2.jpg"]


def test_sequence_shards_round_trip_scans_images_poses_and_projections(argo_root, tmp_path):
    root, logs = argo_root
    write(root, tmp_path / "val")
    shards = S.ShardSet(tmp_path / "val")
    assert shards.num_cameras == len(CAMERAS)
    for seq, log_id in (("00", min(LOG_IDS)), ("01", max(LOG_IDS))):
        info = logs[log_id]
        log = A.ArgoverseLog(info["folder"], cameras=NAMES)
        raw = shards.read_frames(seq, 0, N_SWEEPS - 1)
        assert len(raw) == N_SWEEPS and raw.num_cameras == len(CAMERAS)
        for t in range(N_SWEEPS):
            assert np.array_equal(raw.scans[t], info["scans"][t])
            for k in range(len(CAMERAS)):
                assert np.array_equal(raw.images[t][k], log.image(t, k))  # the nearest image, JPEG bytes kept
        # ground truth: inv(P_{t-1}) P_t of the city_SE3_egovehicle poses, computed here
        expect = np.linalg.inv(info["poses"][:-1]) @ info["poses"][1:]
        assert np.abs(raw.rel_poses - expect).max() < 1e-9
        for k, calib in enumerate(info["calibs"]):
            assert np.allclose(raw.lidar_to_image[k], calib.K @ calib.camera_SE3_ego[:3], atol=1e-12)


def test_clip_shards_transform_to_the_multi_camera_batch_contract(argo_root, tmp_path):
    root, _ = argo_root
    write(root, tmp_path / "train", kind="clips", clip_len=2)
    shards = S.ShardSet(tmp_path / "train")
    raw = shards.read_clip(shards.clips[0])
    T = ClipTransform(
        grid_h=16,
        grid_w=128,
        fov_up_deg=15.0,
        fov_down_deg=-25.0,
        crop_radius=0.0,
        image_h=32,
        image_w=48,
        image_scale=0.5,
    )
    x = T(raw, epoch=0, augment=True)
    Nc = len(CAMERAS)
    assert x["images"].shape == (3, Nc, 3, 32, 48) and x["lidar_to_image"].shape == (3, Nc, 3, 4)
    assert x["image_size"].tolist() == [[24, 32]] * Nc  # 48 x 64 halved
    A_ = T.augmentations(raw.key, raw.frame_index, 0)
    pts = raw.scans[1][:, :3].astype(np.float64)
    moved = pts @ A_[1][:3, :3].T + A_[1][:3, 3]  # frame 1's augmented points
    for k in range(Nc):
        uv_full, depth = project_to_image(torch.from_numpy(pts), torch.from_numpy(raw.lidar_to_image[k]))
        uv_half, depth2 = project_to_image(torch.from_numpy(moved), x["lidar_to_image"][1, k].double())
        front = depth > 0.5
        # pixel centres: u' = (u + 0.5) / 2 - 0.5
        assert torch.allclose(uv_half[front], (uv_full[front] + 0.5) * 0.5 - 0.5, atol=2e-3)
        assert torch.allclose(depth2, depth, atol=1e-3)


def test_image_scale_matrix_keeps_pixel_centres():
    S_ = image_scale_matrix((48, 64), (24, 32))
    corners = np.array([[-0.5, -0.5, 1.0], [63.5, 47.5, 1.0]])  # the image's outer edges
    out = corners @ S_.T
    assert np.allclose(out[:, :2], [[-0.5, -0.5], [31.5, 23.5]])


def test_bad_argoverse_requests_are_clear_errors(argo_root, tmp_path):
    root, _ = argo_root
    with pytest.raises(ConfigError, match="no log 07"):
        S.write_shards(
            S.WriteConfig(str(root), ["07"], str(tmp_path / "x"), 2, dataset="argoverse", split="val", cameras=NAMES),
            progress=False,
        )
    with pytest.raises(ConfigError, match="needs a split"):
        S.write_shards(S.WriteConfig(str(root), [], str(tmp_path / "y"), 2, dataset="argoverse"), progress=False)
    from dvlo4d.errors import DataFormatError

    with pytest.raises(DataFormatError, match="image_raw_ring_front_left"):  # the fixture has 3 of the 7 ring cameras
        S.write_shards(
            S.WriteConfig(str(root), [], str(tmp_path / "z"), 2, dataset="argoverse", split="val"), progress=False
        )


@pytest.mark.slow
def test_cli_writes_argoverse_shards_by_log_id(argo_root, tmp_path):
    root, _ = argo_root
    out = tmp_path / "cli"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "dvlo4d.cli",
            "shards",
            "--argoverse-root",
            str(root),
            "--split",
            "val",
            "--sequences",
            max(LOG_IDS),
            "--cameras",
            ",".join(NAMES),
            "--kind",
            "sequences",
            "--clip-len",
            "2",
            "--out",
            str(out),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert list(summary["sequences"]) == ["01"] and summary["sequences"]["01"]["cameras"] == len(CAMERAS)
    assert summary["sequences"]["01"]["num_frames"] == N_SWEEPS
    bad = subprocess.run(
        [sys.executable, "-m", "dvlo4d.cli", "shards", "--argoverse-root", str(root), "--out", str(tmp_path / "bad")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode != 0 and "--split" in bad.stderr
