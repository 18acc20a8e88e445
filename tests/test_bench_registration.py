"""``dvlo4d bench registration``: its pairs are what they claim (exact counterparts for moved
pairs, the sequence's own motion for real ones), its scores are the textbook figures, and a fresh
network trained on moved pairs measures their motion within tens of steps (its error falls by half)."""
from __future__ import annotations

import json
from argparse import Namespace

import numpy as np
import pytest

from dvlo4d.benchmarks import registration as reg
from dvlo4d.config import load_config
from dvlo4d.data import kitti
from dvlo4d.data.transforms import apply_transform

from .conftest import REPO, tiny_overrides

DEMO = REPO / "conf" / "experiment" / "demo.yaml"  # the recipe the benchmark measures


@pytest.fixture(scope="module")
def setup(tiny_world, tmp_path_factory):
    cfg = load_config(DEMO, tiny_overrides(tiny_world, tmp_path_factory.mktemp("runs"), **{"data.batch_size": 4}))
    train = [reg.load_sequence(tiny_world["kitti"], s, cfg) for s in ("00", "01")]
    val = [reg.load_sequence(tiny_world["kitti"], "08", cfg)]
    return cfg, train, val


def _pixels(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    uvw = np.c_[xyz.astype(np.float64), np.ones(len(xyz))] @ P.T
    return uvw[:, :2] / uvw[:, 2:]


def test_moved_pair_has_exact_counterparts_and_keeps_every_pixel(setup):
    _, train, _ = setup
    rng = np.random.default_rng(0)
    prev, cur, M = reg.sample_pair("moved", train, rng)
    assert cur.xyz.shape == prev.xyz.shape and cur.image is prev.image
    assert not np.allclose(cur.xyz, prev.xyz, atol=0.05)  # it did move
    np.testing.assert_allclose(apply_transform(M, cur.xyz.astype(np.float64)), prev.xyz, atol=1e-4)
    front = prev.xyz[:, 0] > 2.0  # points in front of the camera project in both frames alike
    np.testing.assert_allclose(_pixels(cur.lidar_to_image[0], cur.xyz[front]),
                               _pixels(prev.lidar_to_image[0], prev.xyz[front]), atol=1e-2)
    yaw = np.degrees(np.arctan2(M[1, 0], M[0, 0]))
    assert abs(yaw) <= reg.MAX_YAW_DEG and abs(M[0, 3]) <= reg.MAX_X and abs(M[1, 3]) <= reg.MAX_Y


def test_real_pairs_are_consecutive_frames_with_the_sequence_motion(setup, tiny_world):
    _, train, _ = setup
    seq = kitti.open_sequence(tiny_world["kitti"], "00")
    Tr = seq.calib.Tr  # (4, 4) velodyne -> cam0
    for reverse_prob in (0.0, 1.0):
        prev, cur, T = reg.sample_pair("real", train[:1], np.random.default_rng(5), reverse_prob)
        i = next(k for k, f in enumerate(train[0].frames) if f is (cur if reverse_prob else prev))
        assert (cur if reverse_prob else prev) is train[0].frames[i]
        assert (prev if reverse_prob else cur) is train[0].frames[i + 1]
        # independent of the source: inv(Tr) inv(C_i) C_{i+1} Tr maps frame i+1 into frame i
        forward = np.linalg.inv(Tr) @ np.linalg.inv(seq.poses[i]) @ seq.poses[i + 1] @ Tr
        np.testing.assert_allclose(T, np.linalg.inv(forward) if reverse_prob else forward, atol=1e-6)


def test_pair_scores_are_pearson_and_normalised_rmse():
    rng = np.random.default_rng(1)
    truth, yaw = rng.normal(size=50), rng.normal(size=50)
    perfect = reg.pair_scores(truth, truth, yaw, yaw)
    assert perfect["forward_corr"] == pytest.approx(1.0) and perfect["forward_nrmse"] == pytest.approx(0.0)
    mean = reg.pair_scores(np.full(50, truth.mean()), truth, -yaw, yaw)
    assert mean["forward_nrmse"] == pytest.approx(1.0)  # predicting the mean: no better than nothing
    assert np.isnan(mean["forward_corr"]) and mean["yaw_corr"] == pytest.approx(-1.0)
    noisy = truth + rng.normal(size=50)
    got = reg.pair_scores(noisy, truth, yaw, yaw)
    assert got["forward_corr"] == pytest.approx(np.corrcoef(noisy, truth)[0, 1])
    assert got["forward_nrmse"] == pytest.approx(np.sqrt(np.mean((noisy - truth) ** 2)) / truth.std())


def test_a_fresh_network_learns_moved_pairs_and_the_curve_counts_its_steps(setup):
    cfg, train, val = setup
    batches = {"moved": reg.validation_batches("moved", val, cfg, pairs=32),
               "real": reg.validation_batches("real", val, cfg, pairs=8)}
    pts = reg.registration_curve(cfg, "moved", train, batches, steps=80, every=40, seed=0)
    assert [p["step"] for p in pts] == [0, 40, 80]
    assert [p["pairs_seen"] for p in pts] == [0, 160, 320]
    assert 0 == pts[0]["train_s"] < pts[1]["train_s"] < pts[2]["train_s"]
    assert all(np.isfinite(p["real"]["forward_nrmse"]) for p in pts)
    start, end = pts[0]["moved"], pts[-1]["moved"]
    # the demo recipe's solver already points the right way untrained (correlation ~0.8 with the
    # correspondences and confidences at their initial values); training must bring the size of
    # the motion: measured (seed 0) forward corr 0.78 -> 0.92, nRMSE 0.79 -> 0.44, yaw nRMSE
    # 0.94 -> 0.61 (eval-mode BatchNorm statistics lag a fast-moving network: 0.34 at step 60)
    assert end["forward_corr"] > 0.85 and end["forward_nrmse"] < 0.6 * start["forward_nrmse"], pts
    assert end["yaw_nrmse"] < 0.75 * start["yaw_nrmse"], pts


def test_compare_plots_saved_runs_named_by_their_overrides(tmp_path):
    point = {"step": 0, "real": {"forward_corr": None, "forward_nrmse": 1.0, "yaw_corr": None, "yaw_nrmse": 1.0}}
    later = {"step": 100, "real": {"forward_corr": 0.9, "forward_nrmse": 0.3, "yaw_corr": 0.2, "yaw_nrmse": 0.9}}
    files = []
    for name, overrides in (("a", ["optim.lr=1e-3"]), ("b", [])):
        f = tmp_path / name / "registration.json"
        f.parent.mkdir()
        f.write_text(json.dumps({"overrides": overrides, "curves": {"real": [point, later]}}))
        files.append(str(f))
    out = reg.run(Namespace(compare=files, out=str(tmp_path / "cmp")))
    assert out["compare"] == ["optim.lr=1e-3 (real)", "b (real)"]
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000


def test_real_moved_pair_is_the_real_pair_with_its_current_frame_moved(setup):
    _, train, _ = setup
    prev, cur, T = reg.sample_pair("real", train, np.random.default_rng(9), reverse_prob=0.0)
    prev_m, cur_m, T_m = reg.sample_pair("real-moved", train, np.random.default_rng(9), reverse_prob=0.0)
    assert prev_m is prev and cur_m.xyz.shape == cur.xyz.shape
    # T_m maps the moved current points where T maps the original ones: into the previous frame
    np.testing.assert_allclose(apply_transform(T_m, cur_m.xyz.astype(np.float64)),
                               apply_transform(T, cur.xyz.astype(np.float64)), atol=1e-3)
    assert not np.allclose(T_m, T, atol=1e-3)
