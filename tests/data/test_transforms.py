"""Per-clip transforms: augmentation consistency, 5 Hz composition, noise, crop, projection, images,
and determinism of every random draw."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dvlo4d.data import kitti as K
from dvlo4d.data import transforms as X
from dvlo4d.data.clip_batch import TENSOR_FIELDS, ReadReport
from dvlo4d.data.shards import RawClip, read_kitti_clip
from dvlo4d.errors import ConfigError
from dvlo4d.geometry import se3_inverse
from dvlo4d.projection import project_to_grid, project_to_image
from tests.helpers.kitti_files import IMAGE_HW, make_kitti
from tests.helpers.paths import REPO


def transform(**kw) -> X.ClipTransform:
    base = dict(
        grid_h=16, grid_w=128, fov_up_deg=2.0, fov_down_deg=-24.8, crop_radius=30.0, image_h=32, image_w=96, seed=7
    )
    return X.ClipTransform(**{**base, **kw})


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[RawClip, np.ndarray]:
    root = tmp_path_factory.mktemp("kitti")
    truth = make_kitti(root, {"00": 9})
    return read_kitti_clip(K.open_sequence(root, "00"), 0, 9), truth["00"]["P"]


def test_augmentation_distribution_and_bounds():
    draws = np.stack([X.efficientlo_augmentation(np.random.default_rng(i)) for i in range(400)])
    R, t = draws[:, :3, :3], draws[:, :3, 3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1)
    yaw = np.arctan2(-R[:, 0, 1], R[:, 0, 0])  # R = Rx Ry Rz: R01 = -cos(pitch) sin(yaw)
    assert np.abs(yaw).max() <= 0.1 * np.pi / 4 + 1e-12 and yaw.std() > 0.02
    assert np.all(np.abs(t) <= [1.0, 0.2, 0.15]) and 0.3 < t[:, 0].std() < 0.6
    T = transform(aug_prob=0.5)
    A = T.augmentations("clip", np.arange(400), epoch=0)
    augmented = ~np.all(np.isclose(A, np.eye(4)), axis=(1, 2))
    assert 0.4 < augmented.mean() < 0.6


def test_augmented_targets_keep_geometry_consistent(clip):
    raw, _ = clip
    T = transform(crop_radius=0.0, aug_prob=1.0)
    A = T.augmentations(raw.key, raw.frame_index, epoch=3)
    rel = X.augmented_targets(raw.rel_poses, A)
    for t in range(1, len(raw)):
        before = X.apply_transform(raw.rel_poses[t - 1], raw.scans[t][:, :3]) - raw.scans[t - 1][:, :3]
        cur = T.frame_points(raw.scans[t], A[t], raw.key, t, 3)
        prev = T.frame_points(raw.scans[t - 1], A[t - 1], raw.key, t - 1, 3)
        after = X.apply_transform(rel[t - 1], cur) - prev
        assert np.abs(after).max() < 1e-3 and np.abs(after).max() <= np.abs(before).max() + 1e-4
        assert np.abs(cur - raw.scans[t][:, :3]).max() > 1e-2  # the points really moved


def test_per_clip_augmentation_keeps_the_motion_history_smooth(clip):
    """aug_per="clip": one A for every frame, targets exactly A T inv(A), the points still align;
    on a constant straight the per-clip targets stay constant while per-frame ones are
    anti-correlated noise (the Memory Pose Bank's input)."""
    raw, _ = clip
    T = transform(crop_radius=0.0, aug_prob=1.0, aug_per="clip")
    A = T.augmentations(raw.key, raw.frame_index, epoch=2)
    assert not np.allclose(A[0], np.eye(4)) and np.allclose(A, A[0])
    s = T(raw, epoch=2, augment=True)
    expected = A[0] @ raw.rel_poses @ se3_inverse(A[0])
    assert np.allclose(s["rel_poses"].double().numpy(), expected, atol=1e-5)
    cur = T.frame_points(raw.scans[3], A[3], raw.key, 3, 2)
    prev = T.frame_points(raw.scans[2], A[2], raw.key, 2, 2)
    assert np.abs(X.apply_transform(expected[2], cur) - prev).max() < 1e-3

    straight = np.tile(np.eye(4), (400, 1, 1))
    straight[:, 0, 3] = 1.0  # 1 m per frame forward
    frames = np.arange(401)
    forward = {}
    for per in ("frame", "clip"):
        Tp = transform(aug_prob=1.0, aug_per=per)
        targets = [
            X.augmented_targets(straight[:20], Tp.augmentations(f"c{i}", frames[:21], 0))[:, 0, 3] for i in range(20)
        ]
        forward[per] = np.stack(targets)  # (clips, pairs)
    lag1 = np.corrcoef(forward["frame"][:, :-1].ravel(), forward["frame"][:, 1:].ravel())[0, 1]
    assert forward["frame"].std() > 0.3 and lag1 < -0.4
    assert forward["clip"].std(axis=1).max() < 1e-9  # constant within each clip
    assert 0.9 < forward["clip"].mean() < 1.0 + 1e-9  # conjugation by A keeps |t| = 1 m


def test_aug_per_rejects_unknown_modes_in_a_stored_config_too():
    from dvlo4d.config import from_dict, load_config, to_dict

    stored = to_dict(load_config(REPO / "conf" / "experiment" / "tiny.yaml"))
    stored["data"]["aug_per"] = "pair"  # e.g. a checkpoint's config edited by hand
    with pytest.raises(ConfigError, match="data.aug_per='pair' must be one of frame, clip"):
        from_dict(stored)


def _grid_points(grid: torch.Tensor) -> np.ndarray:
    g = grid.permute(1, 2, 0).reshape(-1, 3).numpy()
    return g[np.abs(g).sum(1) > 0].astype(np.float64)


def _mean_nn_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1).min(1)).mean())


def test_augmented_grids_align_with_updated_ground_truth(clip):
    """End to end through the projection: warping the augmented grid of frame t with the updated
    target aligns it with frame t-1 as well as the un-augmented grids align with the raw target."""
    raw, _ = clip
    T = transform(grid_h=32, grid_w=256, aug_prob=1.0)
    plain, aug = T(raw, epoch=0, augment=False), T(raw, epoch=0, augment=True)
    for t in (1, 4, 8):
        errs = []
        for s in (plain, aug):
            rel = s["rel_poses"][t - 1].double().numpy()
            cur = _grid_points(s["grids"][t]) @ rel[:3, :3].T + rel[:3, 3]
            errs.append(_mean_nn_distance(cur, _grid_points(s["grids"][t - 1])))
        assert errs[1] < errs[0] * 1.5 + 0.05, errs
        wrong = plain["rel_poses"][t - 1].double().numpy()  # the raw target on augmented points
        cur = _grid_points(aug["grids"][t]) @ wrong[:3, :3].T + wrong[:3, 3]
        assert _mean_nn_distance(cur, _grid_points(aug["grids"][t - 1])) > errs[1]


def test_lidar_to_image_projects_augmented_points_like_the_raw_ones(clip):
    raw, _ = clip
    T = transform(crop_radius=0.0, aug_prob=1.0)
    s = T(raw, epoch=1, augment=True)
    A = T.augmentations(raw.key, raw.frame_index, epoch=1)
    pts = raw.scans[2][:, :3].copy()
    uv_raw, d_raw = project_to_image(torch.from_numpy(pts).double(), torch.from_numpy(raw.lidar_to_image[0]))
    moved = torch.from_numpy(X.apply_transform(A[2], pts)).double()
    uv_aug, d_aug = project_to_image(moved, s["lidar_to_image"][2, 0].double())
    front = d_raw > 1.0
    assert torch.allclose(uv_aug[front], uv_raw[front], atol=2e-2) and torch.allclose(d_aug, d_raw, atol=1e-3)


def test_reversed_clip_plays_the_frames_backwards_with_inverted_poses(clip):
    raw, _ = clip
    rev = X.reverse_clip(raw)
    F = len(raw)
    assert rev.frame_index.tolist() == raw.frame_index[::-1].tolist()
    for i in range(F - 1):
        # pair i of the reversed clip maps points of its frame i+1 (original frame F-2-i) into
        # its frame i (original frame F-1-i): checked on the points themselves
        src, dst = raw.scans[F - 2 - i][:, :3], raw.scans[F - 1 - i][:, :3]
        assert rev.scans[i + 1] is raw.scans[F - 2 - i]
        moved = X.apply_transform(rev.rel_poses[i], X.apply_transform(raw.rel_poses[F - 2 - i], dst))
        assert np.allclose(moved, dst, atol=1e-4)  # float32 points
        assert np.allclose(
            X.apply_transform(rev.rel_poses[i], src),
            X.apply_transform(np.linalg.inv(raw.rel_poses[F - 2 - i]), src),
            atol=1e-4,
        )
    whole = np.linalg.multi_dot(list(raw.rel_poses))  # first frame <- last frame
    whole_rev = np.linalg.multi_dot(list(rev.rel_poses))  # last frame <- first frame
    assert np.allclose(whole_rev @ whole, np.eye(4), atol=1e-9)
    twice = X.reverse_clip(rev)
    assert (
        np.allclose(twice.rel_poses, raw.rel_poses, atol=1e-12)
        and twice.frame_index.tolist() == raw.frame_index.tolist()
    )


def test_training_clips_are_reversed_with_reverse_prob_and_evaluation_never(clip):
    raw, _ = clip
    always = transform(reverse_prob=1.0)
    fwd, back = always(raw, epoch=0), always(raw, epoch=0, reverse=True)  # evaluation / training call
    assert torch.equal(back["grids"], fwd["grids"].flip(0)) and torch.equal(back["images"], fwd["images"].flip(0))
    assert back["frame_index"].tolist() == fwd["frame_index"].flip(0).tolist()
    expected = np.linalg.inv(raw.rel_poses[::-1])
    assert np.allclose(back["rel_poses"].double().numpy(), expected, atol=1e-6)
    never = transform(reverse_prob=0.0)
    assert torch.equal(never(raw, epoch=0, reverse=True)["grids"], fwd["grids"])
    half = transform(reverse_prob=0.5)
    draws = [half.reversed(f"clip{k}", epoch) for k in range(100) for epoch in range(4)]
    assert 0.4 < np.mean(draws) < 0.6  # about half, drawn afresh per clip and epoch
    assert draws == [half.reversed(f"clip{k}", epoch) for k in range(100) for epoch in range(4)]  # reproducible
    with pytest.raises(ConfigError, match="reverse_prob"):
        from dvlo4d.config import load_config

        X.ClipTransform.from_config(load_config(None, ["data.reverse_prob=1.5"]).data, seed=0)


def test_five_hz_composes_consecutive_poses(clip):
    raw, P = clip
    fast = X.subsample(raw, 2)
    assert list(fast.frame_index) == [0, 2, 4, 6, 8] and len(fast.rel_poses) == 4
    for k in range(4):
        assert np.allclose(fast.rel_poses[k], raw.rel_poses[2 * k] @ raw.rel_poses[2 * k + 1], atol=1e-12)
        assert np.abs(fast.rel_poses[k] - se3_inverse(P[2 * k]) @ P[2 * k + 2]).max() < 1e-6
        assert fast.scans[k] is raw.scans[2 * k]
    three = X.subsample(raw, 3)  # 8 pairs -> 2 pairs of 3, the last 2 frames dropped
    assert list(three.frame_index) == [0, 3, 6]
    s = transform(frame_step=2)(raw)
    assert s["grids"].shape[0] == 5 and s["rel_poses"].shape == (4, 4, 4)
    assert s["frame_index"].tolist() == [0, 2, 4, 6, 8]


def test_lidar_noise_has_the_configured_sigma_and_is_reproducible(clip):
    raw, _ = clip
    T = transform(crop_radius=0.0, lidar_noise_sigma=0.05)
    eye = np.eye(4)
    a = T.frame_points(raw.scans[0], eye, "k", 0, 0)
    diff = a - raw.scans[0][:, :3]
    assert abs(diff.std() - 0.05) < 0.005 and abs(diff.mean()) < 0.005
    assert np.array_equal(a, T.frame_points(raw.scans[0], eye, "k", 0, 0))
    assert not np.array_equal(a, T.frame_points(raw.scans[0], eye, "k", 0, 1))
    assert np.array_equal(transform(crop_radius=0.0).frame_points(raw.scans[0], eye, "k", 0, 0), raw.scans[0][:, :3])


def test_range_crop_and_projection(clip):
    raw, _ = clip
    xyz = raw.scans[0][:, :3]
    kept = X.range_crop(xyz, 10.0)
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    assert len(kept) == int((r <= 10.0).sum()) and np.hypot(kept[:, 0], kept[:, 1]).max() <= 10.0
    assert X.range_crop(xyz, 0.0) is xyz
    grid = X.project_scan(kept, 16, 128, 2.0, -24.8)
    ref, _ = project_to_grid(torch.from_numpy(kept)[None], 16, 128, 2.0, -24.8)
    assert grid.shape == (3, 16, 128) and torch.equal(grid, ref[0].permute(2, 0, 1))
    s = transform(crop_radius=10.0)(raw)
    g = s["grids"].permute(0, 2, 3, 1).reshape(-1, 3)
    assert torch.hypot(g[:, 0], g[:, 1]).max() <= 10.0 + 1e-5 and (g.abs().sum(1) > 0).sum() > 100


def test_image_normalisation_and_padding():
    img = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    out = X.prepare_image(img, 8, 12)
    assert out.shape == (3, 8, 12) and out.dtype == torch.float32
    c = 1
    expect = (img[..., c] / 255.0 - [0.485, 0.456, 0.406][c]) / [0.229, 0.224, 0.225][c]
    assert np.allclose(out[c, :5, :7].numpy(), expect, atol=1e-6)
    assert out[:, 5:].abs().sum() == 0 and out[:, :, 7:].abs().sum() == 0
    with pytest.raises(ConfigError, match="never resized to fit"):
        X.prepare_image(img, 4, 12)


def test_sample_contract_and_determinism(clip):
    raw, _ = clip
    T = transform(lidar_noise_sigma=0.02)
    a, b = T(raw, 2, True), T(raw, 2, True)
    assert a["grids"].shape == (9, 3, 16, 128) and a["images"].shape == (9, 1, 3, 32, 96)
    assert a["lidar_to_image"].shape == (9, 1, 3, 4) and a["rel_poses"].shape == (8, 4, 4)
    assert a["image_size"].tolist() == [list(IMAGE_HW)] and a["frame_index"].tolist() == list(range(9))
    for k in TENSOR_FIELDS:
        assert torch.equal(a[k], b[k])
    other = T(raw, 3, True)
    assert not torch.equal(a["rel_poses"], other["rel_poses"])
    plain = T(raw, 2, False)
    assert torch.allclose(plain["rel_poses"], torch.from_numpy(raw.rel_poses).float())
    unlabeled = T(
        RawClip(raw.key, raw.sequence, raw.frame_index, raw.scans, raw.images, None, raw.lidar_to_image, raw.Tr)
    )
    assert torch.isnan(unlabeled["rel_poses"]).all()
    batch = X.collate([a, b], sub_clip_len=3, read=ReadReport(corrupt_skipped=1))
    assert batch.grids.shape == (2, 9, 3, 16, 128) and batch.keys == [raw.key] * 2
    assert batch.sub_clip_len == 3 and batch.read.corrupt_skipped == 1 and batch.image_size.shape == (2, 1, 2)
