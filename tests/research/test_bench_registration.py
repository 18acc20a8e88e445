"""``dvlo4d bench registration``: its pairs are what they claim (exact counterparts for moved
pairs, the sequence's own motion for real ones), its scores are the textbook figures, and a fresh
network trained on moved pairs measures their motion within tens of steps (its error falls by half)."""

from __future__ import annotations

import json
from argparse import Namespace

import numpy as np
import pytest

from dvlo4d.benchmarks import registration as reg
from dvlo4d.config import load_config, replaced
from dvlo4d.data import kitti
from dvlo4d.data.transforms import apply_transform
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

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
    np.testing.assert_allclose(
        _pixels(cur.lidar_to_image[0], cur.xyz[front]), _pixels(prev.lidar_to_image[0], prev.xyz[front]), atol=1e-2
    )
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


@pytest.mark.slow
def test_a_fresh_network_learns_moved_pairs_and_the_curve_counts_its_steps(setup):
    cfg, train, val = setup
    # the point-to-point levels (the demo's recipe before), whose soft matches must be learned;
    # the point-to-plane ones register moved pairs untrained (the next test)
    cfg = replaced(cfg, model={"pose_solver": "procrustes"})
    batches = {
        "moved": reg.validation_batches("moved", val, cfg, pairs=32),
        "real": reg.validation_batches("real", val, cfg, pairs=8),
    }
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


def test_point_to_plane_levels_register_moved_pairs_before_training(setup):
    """The demo recipe, untrained: a scan and the same scan moved (yaw up to 3 deg, x up to
    1.5 m) are registered to a few per cent of the motion's spread, and the per-pair rotation
    error is a small part of zero rotation's."""
    cfg, train, val = setup
    assert cfg.model.pose_solver == "point_to_plane"
    batches = {"moved": reg.validation_batches("moved", val, cfg, pairs=16)}
    pts = reg.registration_curve(cfg, "moved", train, batches, steps=0, every=1, seed=0)
    moved = pts[0]["moved"]
    assert moved["forward_corr"] > 0.99 and moved["forward_nrmse"] < 0.1 and moved["yaw_nrmse"] < 0.1, moved
    assert moved["rot_rmse_deg"] < 0.1 * moved["rot_rmse_zero_deg"], moved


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
    np.testing.assert_allclose(
        apply_transform(T_m, cur_m.xyz.astype(np.float64)), apply_transform(T, cur.xyz.astype(np.float64)), atol=1e-3
    )
    assert not np.allclose(T_m, T, atol=1e-3)


def test_lazy_frames_read_the_same_frames_and_keep_cached_ones(setup, tiny_world):
    cfg, train, _ = setup
    lazy = reg.load_sequence(tiny_world["kitti"], "00", cfg, lazy=True)
    assert len(lazy.frames) == len(train[0].frames) and np.array_equal(lazy.rel, train[0].rel)
    for i in (0, 7, len(lazy.frames) - 1):
        np.testing.assert_array_equal(lazy.frames[i].xyz, train[0].frames[i].xyz)
        assert lazy.frames[i].image.equal(train[0].frames[i].image)
    assert lazy.frames[7] is lazy.frames[7]  # cached: the same object
    small = reg.LazyFrames(5, lambda i: object(), cache=2)
    first = small[0]
    small[1], small[2]
    assert small[0] is not first and len(small._kept) == 2  # evicted, read again
    with pytest.raises(IndexError):
        small[5]


@pytest.mark.slow
def test_a_checkpointed_curve_resumes_where_it_stopped_and_matches_an_unbroken_one(setup, tmp_path):
    cfg, train, val = setup
    batches = {"real": reg.validation_batches("real", val, cfg, pairs=4)}
    meta = {"config": "demo", "overrides": []}
    whole = reg.registration_curve(cfg, "real", train, batches, steps=4, every=2, seed=1)
    state = tmp_path / "state_real.pt"
    saved = []
    first = reg.registration_curve(
        cfg,
        "real",
        train,
        batches,
        steps=2,
        every=2,
        seed=1,
        state_path=state,
        checkpoint_every=1,
        meta=meta,
        on_save=lambda pts: saved.append(len(pts)),
    )
    assert [p["step"] for p in first] == [0, 2] and saved == [1, 2] and state.is_file()
    resumed = reg.registration_curve(
        cfg,
        "real",
        train,
        batches,
        steps=4,
        every=2,
        seed=1,
        state_path=state,
        checkpoint_every=2,
        resume=True,
        meta=meta,
    )
    assert [p["step"] for p in resumed] == [0, 2, 4]
    assert resumed[2]["train_s"] > resumed[1]["train_s"] and resumed[2]["pairs_seen"] == 4 * cfg.data.batch_size
    for a, b in zip(whole, resumed):  # the same pairs, the same network: the same scores
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4, nan_ok=True)
        assert a["real"]["forward_nrmse"] == pytest.approx(b["real"]["forward_nrmse"], rel=1e-3)
        assert set(a["real"]["levels"]) == {"l3", "l2", "l1", "l0"}
    done = reg.registration_curve(
        cfg,
        "real",
        train,
        batches,
        steps=4,
        every=2,
        seed=1,
        state_path=state,
        checkpoint_every=2,
        resume=True,
        meta=meta,
    )
    assert done == json.loads(json.dumps(resumed))  # reached --steps: kept as it is
    with pytest.raises(SystemExit, match="another run"):
        reg.registration_curve(
            cfg,
            "real",
            train,
            batches,
            steps=6,
            every=2,
            seed=1,
            state_path=state,
            checkpoint_every=2,
            resume=True,
            meta={**meta, "overrides": ["optim.lr=1"]},
        )


@pytest.mark.slow
def test_the_kitti_preset_path_checkpoints_and_resumes_through_run(tmp_path):
    """``--preset kitti`` on a reduced world: its training and validation sequences are there
    already (tiny-preset frames, so that the test stays cheap; a real run generates KITTI-size ones),
    the curve is checkpointed, the partial JSON written, and ``--resume`` grows it."""
    from dvlo4d.data.synth import generate_dataset

    pytest.importorskip("embreex")
    world = tmp_path / "world"
    generate_dataset(world / "kitti", preset="tiny", sequences=("00",), frames=8, seed=0)
    generate_dataset(world / "kitti", preset="tiny", sequences=("32", "33"), frames=6, seed=2000)
    out = tmp_path / "out"

    def args(steps: int, resume: bool) -> Namespace:
        return Namespace(
            compare=None,
            preset="kitti",
            world=str(world),
            frames=8,
            train_sequences=["00"],
            validation_sequences=["32:6", "33:6"],
            validation_pairs=2,
            config=str(REPO / "conf/experiment/tiny.yaml"),
            kind=["real"],
            steps=steps,
            every=1,
            checkpoint_every=1,
            resume=resume,
            seed=0,
            threads=1,
            out=str(out),
            overrides=["data.batch_size=1", "data.reverse_prob=0.5"],
        )

    first = reg.run(args(2, False))
    assert first["complete"] and first["preset"] == "kitti" and first["train_sequences"] == ["00"]
    assert first["validation_sequence"] == ["32", "33"]
    assert [p["step"] for p in first["curves"]["real"]] == [0, 1, 2]
    assert (out / "state_real.pt").is_file() and (out / "registration.png").is_file()
    grown = reg.run(args(3, True))
    pts = grown["curves"]["real"]
    assert [p["step"] for p in pts] == [0, 1, 2, 3] and pts[:3] == first["curves"]["real"]
    assert pts[3]["pairs_per_s"] > 0 and pts[3]["wall_s"] >= pts[2]["wall_s"]
    assert set(pts[3]["real"]) >= {"forward_corr", "forward_nrmse", "yaw_corr", "yaw_nrmse", "levels"}
    saved = json.loads((out / "registration.json").read_text())
    assert saved["complete"] and [p["step"] for p in saved["curves"]["real"]] == [0, 1, 2, 3]
    probed = reg.run(Namespace(**{**vars(args(3, True)), "probe": True, "probe_pairs": 3}))
    state = probed["states"]["real"]
    assert state["step"] == 3 and state["33"]["pairs"] == 3 and json.loads((out / "probe.json").read_text()) == probed
    assert set(state) >= {"step", "meta", "32", "33"} and set(state["33"]) >= {"refined", "l0", "l3", "true_forward"}
    assert set(state["33"]["refined"]) == {
        "forward",
        "reversed_forward",
        "identical_translation",
        "identical_abs_yaw",
        "abs_yaw",
    }
