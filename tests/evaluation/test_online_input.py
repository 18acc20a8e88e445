"""The online ``Odometry`` API validates its input.

An untrained tiny model is enough (the checks come before the network, and a refused frame
must leave the odometry as it was): scans of the wrong dtype or shape, NaN/Inf points, empty
or unusable scans, images that are channel-first, 0..1 floats, grayscale, RGBA, of another size
than the first frame, too large for the model, or not of the calibration's size.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dvlo4d.config import load_config, to_dict
from dvlo4d.odometry import NoEstimateError, Odometry
from dvlo4d.training.lit import DVLO4DModule
from tests.helpers.paths import REPO

TINY = REPO / "conf" / "experiment" / "tiny.yaml"
H, W = 64, 192  # tiny.yaml's data.image_h / image_w (image_scale 1)


@pytest.fixture(scope="module")
def module() -> DVLO4DModule:
    torch.manual_seed(0)
    return DVLO4DModule(to_dict(load_config(TINY)))


@pytest.fixture
def odo(module, one_thread) -> Odometry:
    return Odometry(module, calib=calib())


def calib(h: int = H, w: int = W) -> np.ndarray:
    """(3, 4) LiDAR -> image projection of a forward camera at the LiDAR, principal point at the
    centre of an h x w image."""
    K = np.array([[w / 2.0, 0.0, w / 2.0], [0.0, w / 2.0, h / 2.0], [0.0, 0.0, 1.0]])
    lidar_to_camera = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    return K @ lidar_to_camera


def scan(n: int = 2000, seed: int = 0, radius: float = 10.0) -> np.ndarray:
    """(n, 4) float32 points on a cylinder wall of ``radius`` around the sensor."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-np.pi, np.pi, n)
    z = rng.uniform(-2.0, 0.5, n)
    return np.stack([radius * np.cos(a), radius * np.sin(a), z, rng.uniform(0, 1, n)], 1).astype(np.float32)


def image(h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_good_frames_give_poses_and_a_refused_frame_changes_nothing(odo):
    assert np.array_equal(odo.step(scan(), image()), np.eye(4))
    with pytest.raises(ValueError):
        odo.step(scan().astype(np.int32), image())
    with pytest.raises(NoEstimateError):
        odo.step(np.zeros((0, 4), np.float32), image())
    pose = odo.step(scan(seed=1), image())
    assert pose.shape == (4, 4) and np.all(np.isfinite(pose)) and len(odo.trajectory) == 2


@pytest.mark.parametrize(
    "points",
    [np.zeros((0, 4), np.float32), np.full((500, 4), np.nan, np.float32), np.full((10, 3), np.inf)],
    ids=["empty", "all-nan", "all-inf"],
)
def test_an_empty_or_all_invalid_scan_has_no_estimate_never_an_invented_motion(odo, points):
    odo.step(scan(), image())
    with pytest.raises(NoEstimateError, match="no finite point .*no motion can be estimated; skip this frame"):
        odo.step(points, image())
    assert len(odo.trajectory) == 1


def test_a_scan_with_no_point_within_the_crop_radius_has_no_estimate(odo):
    with pytest.raises(NoEstimateError, match=r"within data.crop_radius"):
        odo.step(scan(radius=1000.0), image())
    assert len(odo.trajectory) == 0


def test_nan_and_inf_points_are_dropped_with_a_count(odo):
    points = scan(100)
    points[:3, 0] = np.nan
    points[3, 2] = np.inf
    with pytest.warns(RuntimeWarning, match="4 of 100 scan points have NaN/Inf values and were dropped"):
        odo.step(points, image())
    assert len(odo.trajectory) == 1


@pytest.mark.parametrize(
    "points,message",
    [
        (scan().astype(np.int32), "scan dtype int32: pass float32"),
        (scan().astype(np.float16), "scan dtype float16"),
        (scan().reshape(-1), r"got shape \(8000,\) \(a flat buffer\? reshape it"),
        (np.zeros((10, 5), np.float32), r"\(N, 3\) x, y, z or \(N, 4\) .* got shape \(10, 5\)"),
        (scan().tolist(), "scan must be a numpy array"),
    ],
    ids=["int32", "float16", "flat", "five-columns", "list"],
)
def test_a_scan_of_the_wrong_dtype_or_shape_is_a_clear_value_error(odo, points, message):
    with pytest.raises(ValueError, match=message):
        odo.step(points, image())


def test_float64_and_three_column_scans_are_accepted(odo):
    odo.step(scan().astype(np.float64)[:, :3], image())
    assert len(odo.trajectory) == 1


@pytest.mark.parametrize(
    "picture,message",
    [
        (image().transpose(2, 0, 1).copy(), r"shape \(3, 64, 192\): channel-first; pass \(H, W, 3\)"),
        (image().astype(np.float32) / 255.0, r"dtype float32: pass uint8 RGB with values 0..255 \(its values are 0..1"),
        (image().astype(np.float32), "dtype float32: pass uint8 RGB with values 0..255$"),
        (image()[:, :, 0].copy(), r"shape \(64, 192\): grayscale"),
        (image()[:, :, :1].copy(), r"shape \(64, 192, 1\): grayscale"),
        (np.concatenate([image(), image()[:, :, :1]], 2), r"RGBA\? drop the alpha channel"),
    ],
    ids=["channel-first", "float-0-1", "float-0-255", "gray-2d", "gray-1-channel", "rgba"],
)
def test_an_image_not_uint8_rgb_hwc_is_a_clear_value_error(odo, picture, message):
    with pytest.raises(ValueError, match=message):
        odo.step(scan(), picture)


def test_an_image_that_does_not_match_the_calibration_is_refused(odo):
    with pytest.raises(ValueError, match=r"principal point \(96.0, 32.0\) is not near the middle of the 32 x 96 image"):
        odo.step(scan(), image(32, 96))  # half size, the full-size calibration
    odo.step(scan(), image(32, 96), calib(32, 96))  # with its own calibration it is fine
    with pytest.raises(
        ValueError, match=r"image size\(s\) \[\(64, 192\)\] differ from the first frame's \[\(32, 96\)\]"
    ):
        odo.step(scan(), image(), calib())
    odo.reset()
    with pytest.raises(ValueError, match="larger than the model's 64 x 192 input"):
        odo.step(scan(), image(128, 384), calib(128, 384))


def test_camera_and_calib_counts_must_agree(odo):
    with pytest.raises(ValueError, match=r"2 image\(s\) for 1 camera\(s\)"):
        odo.step(scan(), [image(), image()])
    with pytest.raises(ValueError, match=r"calib must be \(3, 4\) or \(N_c, 3, 4\)"):
        odo.step(scan(), image(), np.eye(4))


def test_an_odometry_on_the_cpu_keeps_freed_memory_as_a_dvlo4d_command_does(module, monkeypatch):
    from dvlo4d.runtime import allocator

    calls = []
    monkeypatch.setattr(allocator, "retain_freed_memory", lambda: calls.append(True) or True)
    Odometry(module, calib=calib(), threads=1)
    assert calls == [True]
