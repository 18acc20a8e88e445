"""KITTI t_rel / r_rel, ATE, RPE and the torchmetrics wrapper against independent loop code."""

from __future__ import annotations

import math
import os
import tempfile
import time
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import torch

from dvlo4d.data.kitti import read_poses
from dvlo4d.evaluation.validation_metric import OdometryMetric, decode_sequence, encode_sequence
from dvlo4d.geometry import cam_to_lidar, relative_poses
from dvlo4d.metrics import (
    SEGMENT_LENGTHS,
    align_trajectory,
    ate,
    kitti_odometry_errors,
    kitti_odometry_errors_pooled,
    mean_of_sequences,
    rpe,
    trajectory_distances,
    umeyama_alignment,
)
from tests.helpers.paths import KITTI_METRIC_FIXTURE, KITTI_TR_04_10, free_port

LENGTHS = [100, 200, 300, 400, 500, 600, 700, 800]


# ----------------------------------------------------------------------------- independent reference


def ref_segments(gt, est):
    """The devkit's procedure written out with plain loops: list of (first, last, len, t_err, r_err)."""
    dist = [0.0]
    for i in range(1, len(gt)):
        dx, dy, dz = (gt[i][r][3] - gt[i - 1][r][3] for r in range(3))
        dist.append(dist[-1] + math.sqrt(dx * dx + dy * dy + dz * dz))
    out = []
    for first in range(0, len(gt), 10):
        for length in LENGTHS:
            last = -1
            for i in range(first, len(dist)):
                if dist[i] > dist[first] + length:
                    last = i
                    break
            if last == -1:
                continue
            d_gt = np.linalg.inv(gt[first]) @ gt[last]
            d_est = np.linalg.inv(est[first]) @ est[last]
            e = np.linalg.inv(d_est) @ d_gt
            t = math.sqrt(e[0][3] ** 2 + e[1][3] ** 2 + e[2][3] ** 2)
            c = 0.5 * (e[0][0] + e[1][1] + e[2][2] - 1.0)
            r = math.acos(max(min(c, 1.0), -1.0))
            out.append((first, last, length, t / length, r / length))
    return out


def ref_summary(segs):
    """(t_rel %, r_rel deg/100 m, {len: count})."""
    t = sum(s[3] for s in segs) / len(segs) * 100.0
    r = sum(s[4] for s in segs) / len(segs) * 180.0 / math.pi * 100.0
    counts = {L: sum(1 for s in segs if s[2] == L) for L in LENGTHS}
    return t, r, counts


def rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    R = {
        "x": [[1, 0, 0], [0, c, -s], [0, s, c]],
        "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
        "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]],
    }[axis]
    return np.array(R, dtype=np.float64)


def se3(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def random_drive(n: int, seed: int, stop_every: int = 0) -> np.ndarray:
    """A car-like random trajectory (n, 4, 4): ~1 m forward steps, small yaw/pitch changes;
    with ``stop_every`` some frames do not move (equal distances)."""
    rng = np.random.default_rng(seed)
    P = [np.eye(4)]
    for i in range(1, n):
        step = 0.0 if stop_every and i % stop_every == 0 else rng.uniform(0.5, 1.5)
        d = se3(
            rot("y", rng.normal(0, 0.02)) @ rot("x", rng.normal(0, 0.002)),
            [rng.normal(0, 0.02), rng.normal(0, 0.01), step],
        )
        P.append(P[-1] @ d)
    return np.stack(P)


def perturb(P: np.ndarray, seed: int, sigma_t: float = 0.02, sigma_r: float = 0.002) -> np.ndarray:
    """An estimate: the GT's relative poses with noise, chained."""
    rng = np.random.default_rng(seed)
    out = [P[0]]
    for i in range(1, len(P)):
        rel = np.linalg.inv(P[i - 1]) @ P[i]
        noise = se3(rot("z", rng.normal(0, sigma_r)) @ rot("y", rng.normal(0, sigma_r)), rng.normal(0, sigma_t, 3))
        out.append(out[-1] @ rel @ noise)
    return np.stack(out)


@pytest.fixture(scope="module")
def kitti_pairs(kitti_fixture: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        s: (
            read_poses(kitti_fixture / "poses" / f"{s}.txt"),
            read_poses(kitti_fixture / "estimates" / "example_1" / f"{s}.txt"),
        )
        for s in ("09", "10")
    }


@pytest.fixture(scope="module")
def kitti_ref(kitti_pairs):
    return {s: ref_segments(g, e) for s, (g, e) in kitti_pairs.items()}


# ----------------------------------------------------------------------------- KITTI metric


@pytest.mark.parametrize("seq", ["09", "10"])
def test_kitti_matches_reference_on_real_sequences(kitti_pairs, kitti_ref, seq):
    gt, est = kitti_pairs[seq]
    res = kitti_odometry_errors(gt, est)
    t, r, counts = ref_summary(kitti_ref[seq])
    assert res.t_rel == pytest.approx(t, abs=1e-9)
    assert res.r_rel == pytest.approx(r, abs=1e-9)
    assert res.num_segments == len(kitti_ref[seq])
    assert {int(k): v.num_segments for k, v in res.per_length.items()} == counts
    segs = res.segments
    assert [(int(a), int(b), float(c)) for a, b, c in zip(segs.first_frame, segs.last_frame, segs.length)] == [
        s[:3] for s in kitti_ref[seq]
    ]
    np.testing.assert_allclose(segs.t_err, [s[3] for s in kitti_ref[seq]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(segs.r_err, [s[4] for s in kitti_ref[seq]], rtol=0, atol=1e-12)
    for L in LENGTHS:
        sel = [s for s in kitti_ref[seq] if s[2] == L]
        assert res.per_length[float(L)].t_rel == pytest.approx(sum(s[3] for s in sel) / len(sel) * 100, abs=1e-9)
    # published-style sanity: the example estimate is a few percent off
    assert 1.0 < res.t_rel < 5.0 and 0.1 < res.r_rel < 1.0


def test_kitti_pooled_and_mean_of_sequences(kitti_pairs, kitti_ref):
    pooled = kitti_odometry_errors_pooled(kitti_pairs)
    t, r, counts = ref_summary(kitti_ref["09"] + kitti_ref["10"])
    assert pooled.t_rel == pytest.approx(t, abs=1e-9) and pooled.r_rel == pytest.approx(r, abs=1e-9)
    assert pooled.num_segments == len(kitti_ref["09"]) + len(kitti_ref["10"])
    assert {int(k): v.num_segments for k, v in pooled.per_length.items()} == counts
    per = {s: kitti_odometry_errors(g, e) for s, (g, e) in kitti_pairs.items()}
    t_mean, r_mean = mean_of_sequences(per)
    assert t_mean == pytest.approx((ref_summary(kitti_ref["09"])[0] + ref_summary(kitti_ref["10"])[0]) / 2, abs=1e-9)
    assert r_mean == pytest.approx((ref_summary(kitti_ref["09"])[1] + ref_summary(kitti_ref["10"])[1]) / 2, abs=1e-9)
    assert t_mean != pytest.approx(pooled.t_rel, abs=1e-3)  # the two figures differ (segment weighting)


@pytest.mark.parametrize("seed,stop_every", [(0, 0), (1, 7), (2, 3)])
def test_kitti_matches_reference_on_synthetic(seed, stop_every):
    gt = random_drive(1100, seed, stop_every)
    est = perturb(gt, seed + 100)
    res = kitti_odometry_errors(gt, est)
    segs = ref_segments(gt, est)
    t, r, counts = ref_summary(segs)
    assert res.t_rel == pytest.approx(t, abs=1e-9) and res.r_rel == pytest.approx(r, abs=1e-9)
    assert {int(k): v.num_segments for k, v in res.per_length.items()} == counts


def test_kitti_segment_boundaries_are_strict():
    """1 m per frame exactly: the end of a 100 m segment from frame f is f + 101 (dist must exceed)."""
    n = 301
    gt = np.stack([se3(np.eye(3), [0, 0, float(i)]) for i in range(n)])
    np.testing.assert_array_equal(trajectory_distances(gt), np.arange(n, dtype=float))
    res = kitti_odometry_errors(gt, gt)
    # length L from first f needs f + L + 1 <= 300 and f a multiple of 10
    expected = {L: len([f for f in range(0, n, 10) if f + L + 1 <= n - 1]) for L in LENGTHS}
    assert {int(k): v.num_segments for k, v in res.per_length.items()} == expected
    assert expected[100] == 20 and expected[200] == 10 and expected[300] == 0
    sel = res.segments.length == 100
    np.testing.assert_array_equal(res.segments.last_frame[sel] - res.segments.first_frame[sel], 101)


def test_kitti_scaled_estimate_gives_one_percent(kitti_pairs):
    """Every translation x1.01: the segment error is 1 % of the GT chord, so t_rel is 1 % times
    chord/length -- near 1 % on a straight drive, 0.76 % on the winding sequence 09."""
    steps = np.random.default_rng(11).uniform(0.5, 1.5, 999)
    straight = np.stack([se3(np.eye(3), [0.0, 0.0, z]) for z in np.concatenate([[0.0], np.cumsum(steps)])])
    scaled = straight.copy()
    scaled[:, :3, 3] *= 1.01
    res = kitti_odometry_errors(straight, scaled)
    assert 1.0 <= res.t_rel < 1.01 and res.r_rel == pytest.approx(0.0, abs=1e-9)
    gt, _ = kitti_pairs["09"]
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    res = kitti_odometry_errors(gt, est)
    t, r, _ = ref_summary(ref_segments(gt, est))
    assert res.t_rel == pytest.approx(t, abs=1e-9) and res.r_rel == pytest.approx(0.0, abs=1e-6)
    zero = kitti_odometry_errors(gt, np.repeat(np.eye(4)[None], len(gt), 0))  # t_err = chord / length
    assert res.t_rel == pytest.approx(0.01 * zero.t_rel, rel=1e-6)


def test_kitti_identity_estimate_is_zero(kitti_pairs):
    gt, _ = kitti_pairs["10"]
    res = kitti_odometry_errors(gt, gt.copy())
    assert res.t_rel == pytest.approx(0.0, abs=1e-10) and res.r_rel == pytest.approx(0.0, abs=1e-5)
    assert res.num_segments == len(ref_segments(gt, gt))


def test_kitti_too_short_is_nan_with_warning():
    gt = random_drive(60, 3)  # ~60 m
    with pytest.warns(RuntimeWarning, match="no KITTI segment"):
        res = kitti_odometry_errors(gt, perturb(gt, 4))
    assert math.isnan(res.t_rel) and math.isnan(res.r_rel) and res.num_segments == 0
    assert all(math.isnan(v.t_rel) and v.num_segments == 0 for v in res.per_length.values())


def test_kitti_accepts_torch_and_3x4(kitti_pairs):
    gt, est = kitti_pairs["10"]
    a = kitti_odometry_errors(gt, est)
    b = kitti_odometry_errors(torch.from_numpy(gt).float(), torch.from_numpy(est[:, :3, :]))
    assert b.t_rel == pytest.approx(a.t_rel, rel=1e-5)  # float32 input
    c = kitti_odometry_errors(gt[:, :3, :], torch.from_numpy(est))
    assert c.t_rel == a.t_rel and c.r_rel == a.r_rel
    with pytest.raises(ValueError, match="must match"):
        kitti_odometry_errors(gt, est[:-1])
    assert tuple(SEGMENT_LENGTHS) == tuple(float(L) for L in LENGTHS)


# ----------------------------------------------------------------------------- ATE


def test_ate_pure_offset():
    gt = random_drive(200, 5)
    est = gt.copy()
    est[:, :3, 3] += np.array([3.0, -1.0, 2.0])
    assert ate(gt, est, "se3").rmse == pytest.approx(0.0, abs=1e-9)
    res = ate(gt, est, "none")
    assert res.rmse == pytest.approx(math.sqrt(14.0), abs=1e-12) and res.max == pytest.approx(
        math.sqrt(14.0), abs=1e-12
    )


def test_ate_pure_rotation():
    gt = random_drive(200, 6)
    W = se3(rot("y", 0.3) @ rot("x", 0.1), [0, 0, 0])
    est = W[None] @ gt  # the whole trajectory rotated about the world origin
    res = ate(gt, est, "se3")
    assert res.rmse == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(res.alignment[:3, :3], W[:3, :3].T, atol=1e-9)
    d = [np.linalg.norm(gt[i, :3, 3] - est[i, :3, 3]) for i in range(len(gt))]
    assert ate(gt, est, "none").rmse == pytest.approx(math.sqrt(sum(x * x for x in d) / len(d)), abs=1e-9)


def test_ate_known_sim3():
    gt = random_drive(300, 7)
    s, R, t = 0.5, rot("z", 0.7) @ rot("y", -0.4), np.array([10.0, -4.0, 2.0])
    est = gt.copy()
    est[:, :3, 3] = s * gt[:, :3, 3] @ R.T + t
    sim = ate(gt, est, "sim3")
    assert sim.rmse == pytest.approx(0.0, abs=1e-8)
    assert sim.scale == pytest.approx(1 / s, rel=1e-10)
    aligned = align_trajectory(gt, est, "sim3")
    np.testing.assert_allclose(aligned[:, :3, 3], gt[:, :3, 3], atol=1e-8)
    np.testing.assert_allclose(
        aligned[:, :3, :3], R.T @ est[:, :3, :3], atol=1e-9
    )  # orientations turned by the alignment
    se = ate(gt, est, "se3")
    assert se.rmse > 1.0 and se.scale == 1.0
    # the se3 optimum: no rigid motion beats it (perturbations increase the error)
    for k in range(3):
        T = se.alignment.copy()
        T[k, 3] += 0.1
        moved = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
        assert np.sqrt(np.mean(np.sum((gt[:, :3, 3] - moved) ** 2, 1))) > se.rmse


def test_umeyama_recovers_transform_and_never_reflects():
    rng = np.random.default_rng(8)
    src = rng.normal(size=(50, 3))
    R = rot("x", 0.3) @ rot("z", -1.1)
    dst = 2.5 * src @ R.T + np.array([1.0, 2.0, 3.0])
    s, R_est, t = umeyama_alignment(src, dst, with_scale=True)
    assert s == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t, [1, 2, 3], atol=1e-12)
    mirrored = src * np.array([1.0, 1.0, -1.0])
    _, R_m, _ = umeyama_alignment(src, mirrored, with_scale=False)
    assert np.linalg.det(R_m) == pytest.approx(1.0, abs=1e-12)
    s0, R0, t0 = umeyama_alignment(np.zeros((5, 3)), src[:5], with_scale=True)
    assert s0 == 0.0 and np.allclose(R0, np.eye(3)) and np.allclose(t0, src[:5].mean(0))


# ----------------------------------------------------------------------------- RPE


def test_rpe_hand_built():
    gt = random_drive(150, 9)
    offset = gt.copy()
    offset[:, :3, 3] += 5.0
    r = rpe(gt, offset)
    assert r.trans_rmse == pytest.approx(0.0, abs=1e-9) and r.rot_rmse == pytest.approx(0.0, abs=1e-5)
    # every relative pose gets an extra local translation d: error |d| per pair
    d = se3(np.eye(3), [0.1, 0.0, 0.2])
    est = [gt[0]]
    for i in range(1, len(gt)):
        est.append(est[-1] @ np.linalg.inv(gt[i - 1]) @ gt[i] @ d)
    r = rpe(gt, np.stack(est))
    assert r.trans_mean == pytest.approx(math.sqrt(0.05), abs=1e-9) and r.trans_rmse == pytest.approx(
        math.sqrt(0.05), abs=1e-9
    )
    assert r.rot_rmse == pytest.approx(0.0, abs=1e-5) and r.num_pairs == 149
    # an extra yaw of 0.5 deg per pair: rotation error 0.5 deg, no translation error
    q = se3(rot("z", math.radians(0.5)), [0, 0, 0])
    est = [gt[0]]
    for i in range(1, len(gt)):
        est.append(est[-1] @ np.linalg.inv(gt[i - 1]) @ gt[i] @ q)
    r = rpe(gt, np.stack(est))
    assert r.rot_mean == pytest.approx(0.5, abs=1e-7) and r.rot_rmse == pytest.approx(0.5, abs=1e-7)
    assert r.trans_rmse == pytest.approx(0.0, abs=1e-9)


def test_rpe_delta_matches_loop(kitti_pairs):
    gt, est = kitti_pairs["10"]
    delta = 10
    t, a = [], []
    for i in range(len(gt) - delta):
        e = np.linalg.inv(np.linalg.inv(est[i]) @ est[i + delta]) @ (np.linalg.inv(gt[i]) @ gt[i + delta])
        t.append(np.linalg.norm(e[:3, 3]))
        v = (e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1])  # the angle by atan2 (float64)
        a.append(math.degrees(math.atan2(0.5 * math.hypot(*v), 0.5 * (np.trace(e[:3, :3]) - 1))))
    r = rpe(gt, est, delta)
    assert r.num_pairs == len(t)
    assert r.trans_mean == pytest.approx(np.mean(t), abs=1e-9) and r.trans_rmse == pytest.approx(
        math.sqrt(np.mean(np.square(t))), abs=1e-9
    )
    assert r.rot_mean == pytest.approx(np.mean(a), abs=1e-9) and r.rot_rmse == pytest.approx(
        math.sqrt(np.mean(np.square(a))), abs=1e-9
    )
    with pytest.warns(RuntimeWarning):
        assert math.isnan(rpe(gt[:3], est[:3], 5).trans_mean)


# ----------------------------------------------------------------------------- torchmetrics wrapper


def _batches(pairs, rng, batch=37, duplicates=50):
    """Relative poses of every pair of every sequence, shuffled, some repeated, in batches."""
    rows = []
    for seq, (gt, est) in pairs.items():
        rg, re_ = relative_poses(gt), relative_poses(est)
        rows += [(seq, i, re_[i], rg[i]) for i in range(len(rg))]
    order = rng.permutation(len(rows))
    order = np.concatenate([order, rng.choice(len(rows), duplicates)])
    for k in range(0, len(order), batch):
        chunk = [rows[j] for j in order[k : k + batch]]
        yield (
            [c[0] for c in chunk],
            torch.tensor([c[1] for c in chunk]),
            torch.from_numpy(np.stack([c[2] for c in chunk])),
            torch.from_numpy(np.stack([c[3] for c in chunk])),
        )


def test_sequence_codes_roundtrip():
    for s in ("07", "10", "synth0", "a"):
        assert decode_sequence(encode_sequence(s)) == s
        assert float(encode_sequence(s)) == encode_sequence(s)  # exact in a float64 state
    with pytest.raises(ValueError):
        encode_sequence("toolongid")


def test_metric_matches_functions(kitti_pairs):
    m = OdometryMetric()
    for b in _batches(kitti_pairs, np.random.default_rng(0)):
        m.update(*b)
    out = m.compute()
    for s, (g, e) in kitti_pairs.items():
        ref = kitti_odometry_errors(g, e)
        assert out[f"t_rel/{s}"].item() == pytest.approx(ref.t_rel, abs=1e-9)
        assert out[f"r_rel/{s}"].item() == pytest.approx(ref.r_rel, abs=1e-9)
        assert out[f"rpe_t/{s}"].item() == pytest.approx(rpe(g, e).trans_rmse, abs=1e-9)
    assert out["t_rel_mean"].item() == pytest.approx(
        np.mean([out["t_rel/09"].item(), out["t_rel/10"].item()]), abs=1e-12
    )
    trajs = m.trajectories()
    assert list(trajs) == ["09", "10"]
    m.update(["11"], torch.tensor([0]), torch.eye(4)[None].double(), torch.eye(4)[None].double())
    assert "11" in m.trajectories()  # an update after compute() invalidates the scored trajectories
    m.reset()
    assert m.trajectories() == {}
    # chaining 1200 solved relative poses of the 7-digit KITTI matrices drifts by ~1e-7 m
    np.testing.assert_allclose(trajs["10"][0], kitti_pairs["10"][0], atol=1e-6)
    np.testing.assert_allclose(trajs["10"][1], kitti_pairs["10"][1], atol=1e-6)


def test_metric_lidar_frame_with_tr(kitti_pairs):
    """LiDAR-frame relative poses plus Tr score like the camera-0 files."""
    gt, est = kitti_pairs["10"]
    rg, re_ = cam_to_lidar(relative_poses(gt), KITTI_TR_04_10), cam_to_lidar(relative_poses(est), KITTI_TR_04_10)
    m = OdometryMetric(tr={"10": KITTI_TR_04_10})
    n = len(rg)
    m.update(["10"] * n, torch.arange(n), torch.from_numpy(re_), torch.from_numpy(rg))
    out = m.compute()
    ref = kitti_odometry_errors(gt, est)
    assert out["t_rel/10"].item() == pytest.approx(ref.t_rel, abs=1e-9)
    assert out["r_rel/10"].item() == pytest.approx(ref.r_rel, abs=1e-9)
    lidar_only = OdometryMetric()
    lidar_only.update(["10"] * n, torch.arange(n), torch.from_numpy(re_), torch.from_numpy(rg))
    assert lidar_only.compute()["t_rel/10"].item() != pytest.approx(ref.t_rel, abs=1e-6)  # the frame matters


def test_metric_with_nothing_is_nan_not_crash():
    m = OdometryMetric()
    with pytest.warns(RuntimeWarning, match="no pair"), pytest.warns(UserWarning, match="before the ``update``"):
        out = m.compute()
    assert set(out) == {"t_rel_mean", "r_rel_mean", "rpe_t_mean", "rpe_r_mean"}
    assert all(math.isnan(v.item()) for v in out.values())
    assert m.trajectories() == {}


def _ddp_worker(rank: int, world: int, port: int, out_dir: str) -> None:
    """Rank r holds its share of the pairs (rank 0 also duplicates some of rank 1's) for metric
    ``split``; for metric ``idle`` rank 1 holds nothing. Rank 0 saves both results."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world, timeout=timedelta(seconds=30))
    try:
        pairs = {
            s: (
                read_poses(KITTI_METRIC_FIXTURE / "poses" / f"{s}.txt")[:700],
                read_poses(KITTI_METRIC_FIXTURE / "estimates" / "example_1" / f"{s}.txt")[:700],
            )
            for s in ("09", "10")
        }
        batches = list(_batches(pairs, np.random.default_rng(1)))
        split, idle = OdometryMetric(), OdometryMetric()
        for k, b in enumerate(batches):
            if k % world == rank or (rank == 0 and k % 5 == 1):
                split.update(*b)
            if rank == 0:
                idle.update(*b)
        res = {"split": split.compute(), "idle": idle.compute()}
        if rank == 0:  # trajectories() communicates nothing: rank 0 alone may call it (as for plots)
            torch.save({"res": res, "traj10": split.trajectories()["10"]}, Path(out_dir) / "ddp.pt")
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_metric_gathers_across_two_gloo_ranks(kitti_fixture):
    with tempfile.TemporaryDirectory() as tmp:
        ctx = torch.multiprocessing.start_processes(
            _ddp_worker, args=(2, free_port(), tmp), nprocs=2, join=False, start_method="spawn"
        )
        deadline = time.monotonic() + 60
        while not ctx.join(timeout=1):
            if time.monotonic() > deadline:
                for p in ctx.processes:
                    p.kill()
                pytest.fail("2-rank gloo run did not finish in 60 s")
        saved = torch.load(Path(tmp) / "ddp.pt", weights_only=False)
    for s in ("09", "10"):
        g = read_poses(kitti_fixture / "poses" / f"{s}.txt")[:700]
        e = read_poses(kitti_fixture / "estimates" / "example_1" / f"{s}.txt")[:700]
        ref = kitti_odometry_errors(g, e)
        for name in ("split", "idle"):
            assert saved["res"][name][f"t_rel/{s}"].item() == pytest.approx(ref.t_rel, abs=1e-9)
            assert saved["res"][name][f"r_rel/{s}"].item() == pytest.approx(ref.r_rel, abs=1e-9)
        if s == "10":
            np.testing.assert_allclose(saved["traj10"][1], e, atol=1e-6)


def test_rotation_angle_deg_resolves_hundredths_of_a_degree_that_acos_cannot():
    """Float32 pose matrices of a 0.005-deg turn: the devkit's acos reads rounding as rotation
    (its slope is infinite at zero); the float64 atan2 of the RPE gives the angle."""
    from dvlo4d.metrics import _rotation_angle, rotation_angle_deg

    rng = np.random.default_rng(0)
    got_atan2, got_acos = [], []
    for _ in range(200):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        a = math.radians(0.005)
        R = (np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K).astype(np.float32)
        got_atan2.append(float(rotation_angle_deg(R)))
        got_acos.append(math.degrees(float(_rotation_angle(R.astype(np.float64)))))
    assert np.max(np.abs(np.array(got_atan2) - 0.005)) < 2e-4
    assert np.max(np.abs(np.array(got_acos) - 0.005)) > 5 * np.max(np.abs(np.array(got_atan2) - 0.005))
    assert float(rotation_angle_deg(np.diag([1.0, -1.0, -1.0]))) == pytest.approx(180.0)
    assert rotation_angle_deg(np.eye(4)[None].repeat(3, 0)).shape == (3,)


def test_rpe_rotation_of_a_trajectory_with_a_known_per_pair_error():
    """Every estimated step turns 0.01 deg more than the truth: the RPE rotation is 0.01 deg."""
    from dvlo4d.metrics import rpe

    def turn(deg: float, x: float) -> np.ndarray:
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[0, 3] = x
        return T

    gt, est = [np.eye(4)], [np.eye(4)]
    for i in range(50):
        gt.append(gt[-1] @ turn(0.3 * math.sin(i / 5), 1.0))
        est.append(est[-1] @ turn(0.3 * math.sin(i / 5) + 0.01, 1.0))
    r = rpe(np.array(gt, dtype=np.float32), np.array(est, dtype=np.float32))
    assert r.rot_mean == pytest.approx(0.01, abs=5e-4) and r.rot_rmse == pytest.approx(0.01, abs=5e-4)
