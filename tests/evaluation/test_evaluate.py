"""Issues 7 and 8: ``dvlo4d evaluate`` writes every output file from either source, the robustness
settings, and the online :class:`Odometry` API reproducing ``evaluate`` frame by frame.

One short fit (module scope) gives the checkpoint; every evaluation of sequence 08 (21 frames)
runs once and is shared by the tests that read it (the tiny network costs ~0.05 s a pair on one CPU thread).
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import matplotlib.image as mpimg
import numpy as np
import pytest
import torch

from dvlo4d import cli
from dvlo4d.config import load_config
from dvlo4d.data import kitti
from dvlo4d.data.shards import WriteConfig, write_shards
from dvlo4d.errors import ConfigError
from dvlo4d.evaluation.evaluate import evaluate
from dvlo4d.evaluation.report import CSV_COLUMNS
from dvlo4d.geometry import lidar_to_cam, relative_poses
from dvlo4d.odometry import Odometry
from dvlo4d.training.train import fit, run_dir
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"
SEQ = "08"
N_FRAMES = 21


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """One intra-op thread while this module runs (restored after): on the 2 shared CPU cores of
    CI, two OpenMP threads competing with another process made the tiny net ~50x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def ckpt(tiny_world, tmp_path_factory) -> Path:
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world,
            tmp_path_factory.mktemp("eval_fit"),
            **{"run.name": "eval", "trainer.limit_train_batches": 2, "trainer.check_val_every_n_epoch": 100},
        ),
    )
    fit(cfg)
    path = run_dir(cfg) / "checkpoints" / "last.ckpt"
    assert path.is_file()
    return path


class Runs:
    """``dvlo4d evaluate`` runs on sequence 08, each made once on first use."""

    def __init__(self, ckpt: Path, world: dict[str, Path], root: Path):
        self.ckpt, self.world, self.root = ckpt, world, root
        self._done: dict[str, Path] = {}

    def get(self, name: str, *args: str) -> Path:
        if name not in self._done:
            out = self.root / name
            rc = cli.main(
                ["evaluate", "--ckpt", str(self.ckpt), "--sequences", SEQ, "--out", str(out), "--no-progress", *args]
            )
            assert rc == 0, name
            self._done[name] = out
        return self._done[name]

    @property
    def kitti(self) -> Path:  # 10 Hz from the KITTI root, with the reference rows
        return self.get("kitti", "--kitti-root", str(self.world["kitti"]), "--baselines")

    @property
    def kiss(self) -> Path:  # 10 Hz from the sequences shard set, the KISS-ICP row alone
        return self.get("kiss", "--shards", str(self.world["val"]), "--baselines", "kiss-icp")

    @property
    def shards(self) -> Path:  # 10 Hz from the sequences shard set, no reference rows
        return self.get("shards", "--shards", str(self.world["val"]), "--baselines", "none")

    @property
    def hz5(self) -> Path:
        return self.get("hz5", "--kitti-root", str(self.world["kitti"]), "--setting", "5hz")

    @property
    def noise(self) -> Path:
        return self.get("noise", "--shards", str(self.world["val"]), "--setting", "noise", "--noise-sigma", "0.05")


@pytest.fixture(scope="module")
def runs(ckpt, tiny_world, tmp_path_factory) -> Runs:
    return Runs(ckpt, tiny_world, tmp_path_factory.mktemp("eval_runs"))


@pytest.fixture(scope="module")
def seq08(tiny_world) -> kitti.KittiSequence:
    seq = kitti.open_sequence(tiny_world["kitti"], SEQ)
    assert len(seq) == N_FRAMES and seq.labeled
    return seq


def read_pose_lines(path: Path) -> np.ndarray:
    """A KITTI poses file, checked line by line: (N, 4, 4)."""
    lines = path.read_text().splitlines()
    rows = [[float(v) for v in line.split()] for line in lines]
    assert all(len(r) == 12 for r in rows), path
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3] = np.array(rows).reshape(-1, 3, 4)
    return poses


def assert_png_with_content(path: Path) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.ndim == 3 and min(img.shape[:2]) >= 100, path
    # a real plot: a white canvas with dark axes/labels and coloured lines, not one flat colour
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) > 10 and img.std() > 5.0, (path, len(colours), img.std())
    assert (img.min(axis=2) < 100).mean() > 0.002, path  # some dark ink (text, axes, curves)


# ----------------------------------------------------------------------------- evaluate's outputs


@pytest.mark.slow
def test_evaluate_writes_kitti_pose_files_anchored_at_the_ground_truth(runs, seq08):
    poses = read_pose_lines(runs.kitti / "poses" / f"{SEQ}.txt")
    assert poses.shape == (N_FRAMES, 4, 4)  # one line per frame
    assert np.allclose(poses[0], seq08.poses[0], rtol=0, atol=1e-12)
    assert np.isfinite(poses).all()
    R = poses[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6)  # proper rigid poses
    # the estimate moves (a trained-for-two-batches net, not the zero-motion row)
    assert np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]) > 1e-3
    # round trip with the package's own reader
    assert np.allclose(kitti.read_poses(runs.kitti / "poses" / f"{SEQ}.txt"), poses, rtol=0, atol=0)


def test_evaluate_writes_metrics_table_and_baselines(runs, seq08):
    out = runs.kitti
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["method"] == "DVLO4D" and set(doc["baselines"]) == {"Zero motion", "Mean velocity"}
    s = doc["sequences"][SEQ]
    assert s["num_frames"] == N_FRAMES
    ate = s["ate_se3"]["rmse"]
    assert np.isfinite(ate) and ate >= 0 and s["ate_sim3"]["rmse"] <= ate + 1e-9  # Sim(3) fits at least as well

    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    by = {(r["method"], r["sequence"]): r for r in rows}
    for method in ("DVLO4D", "Zero motion", "Mean velocity"):
        assert {(method, SEQ), (method, "mean_of_sequences"), (method, "pooled")} <= set(by)
    assert float(by[("DVLO4D", SEQ)]["ate_se3_rmse"]) == pytest.approx(ate, rel=1e-12)

    # table.md laid out like the paper's Table I: Method | per-sequence t_rel, r_rel | mean columns
    table = (out / "table.md").read_text().splitlines()
    header = next(i for i, line in enumerate(table) if line.startswith("| Method |"))
    cells = [c.strip() for c in table[header].strip("|").split("|")]
    assert cells == ["Method", f"{SEQ} t_rel", f"{SEQ} r_rel", "Mean t_rel", "Mean r_rel"]
    assert table[header + 1].startswith("|---|")
    methods = [line.split("|")[1].strip() for line in table[header + 2 : header + 5]]
    assert methods == ["DVLO4D", "Zero motion", "Mean velocity"]
    ate_rows = [line for line in table if line.startswith("| DVLO4D | 08 |")]
    assert len(ate_rows) == 1 and f"{ate:.3f}" in ate_rows[0]

    # reference trajectories: zero motion stays at the first GT pose
    zero = read_pose_lines(out / "baselines" / "zero_motion" / f"{SEQ}.txt")
    assert zero.shape == (N_FRAMES, 4, 4) and np.allclose(zero, seq08.poses[0], atol=1e-12)
    const = read_pose_lines(out / "baselines" / "mean_velocity" / f"{SEQ}.txt")
    assert const.shape == (N_FRAMES, 4, 4) and np.allclose(const[0], seq08.poses[0], atol=1e-12)
    # mean velocity: every step is the GT's mean relative translation (an oracle of the speed)
    gt_mean_step = np.linalg.norm(relative_poses(seq08.poses)[:, :3, 3].mean(axis=0))
    const_step = np.linalg.norm(np.diff(const[:, :3, 3], axis=0), axis=1)
    assert gt_mean_step > 0.1 and np.allclose(const_step, gt_mean_step, rtol=1e-9, atol=1e-12)
    assert by[("Zero motion", SEQ)]["ate_se3_rmse"] != by[("Mean velocity", SEQ)]["ate_se3_rmse"]


def test_evaluate_plots_open_as_png_images(runs):
    plots = runs.kitti / "plots"
    assert sorted(p.name for p in plots.iterdir()) == [
        "errors_per_length.png",
        "sequences.png",
        f"trajectory_{SEQ}.png",
    ]
    for p in plots.iterdir():
        assert_png_with_content(p)
    img = mpimg.imread(plots / f"trajectory_{SEQ}.png")
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img[..., :3].std() > 0.02


def test_kitti_root_and_shards_give_the_same_poses(runs):
    a = read_pose_lines(runs.kitti / "poses" / f"{SEQ}.txt")
    b = read_pose_lines(runs.shards / "poses" / f"{SEQ}.txt")
    assert a.shape == b.shape == (N_FRAMES, 4, 4)
    assert np.abs(a - b).max() <= 1e-6
    ja = json.loads((runs.kitti / "metrics.json").read_text())["sequences"][SEQ]
    jb = json.loads((runs.shards / "metrics.json").read_text())["sequences"][SEQ]
    # the ground truth rebuilt from the shards' relative poses scores the same
    assert jb["ate_se3"]["rmse"] == pytest.approx(ja["ate_se3"]["rmse"], abs=1e-6)
    assert jb["rpe"] == pytest.approx(ja["rpe"], abs=1e-6)
    assert not (runs.shards / "baselines").exists()  # --baselines none: no reference rows


@pytest.mark.slow
def test_5hz_setting_scores_every_second_frame(runs, seq08, ckpt):
    poses = read_pose_lines(runs.hz5 / "poses" / f"{SEQ}.txt")
    assert poses.shape == (11, 4, 4)  # frames 0, 2, ..., 20
    assert np.allclose(poses[0], seq08.poses[0], atol=1e-12)
    doc = json.loads((runs.hz5 / "metrics.json").read_text())
    assert doc["sequences"][SEQ]["num_frames"] == 11
    # the pairs are (t-2, t): the online API fed frames 0, 2, ..., 20 gives the same trajectory
    odo = Odometry.from_checkpoint(ckpt)
    for i in range(0, N_FRAMES, 2):
        odo.step(seq08.scan(i), seq08.image(i), seq08.calib)
    online = seq08.poses[0] @ lidar_to_cam(odo.trajectory, seq08.calib.Tr)
    assert np.abs(online - poses).max() <= 1e-5


def test_noise_setting_differs_from_10hz_but_stays_finite(runs):
    clean = read_pose_lines(runs.shards / "poses" / f"{SEQ}.txt")
    noisy = read_pose_lines(runs.noise / "poses" / f"{SEQ}.txt")
    assert noisy.shape == clean.shape and np.isfinite(noisy).all()
    assert np.allclose(noisy[0], clean[0], atol=1e-12)  # same anchor
    assert np.abs(noisy[1:, :3, 3] - clean[1:, :3, 3]).max() > 1e-4
    doc = json.loads((runs.noise / "metrics.json").read_text())
    assert np.isfinite(doc["sequences"][SEQ]["ate_se3"]["rmse"])


# ----------------------------------------------------------------------------- the online API


def test_odometry_frame_by_frame_matches_evaluate(runs, seq08, ckpt):
    odo = Odometry.from_checkpoint(ckpt, device="cpu")
    for i in range(N_FRAMES):
        pose = odo.step(seq08.scan(i), seq08.image(i), seq08.calib)
        if i == 0:
            assert np.array_equal(pose, np.eye(4))
    traj = odo.trajectory
    assert traj.shape == (N_FRAMES, 4, 4) and np.array_equal(traj[0], np.eye(4))
    # evaluate starts at the GT's first pose: anchor the camera-0 trajectory the same way
    online = seq08.poses[0] @ lidar_to_cam(traj, seq08.calib.Tr)
    offline = read_pose_lines(runs.kitti / "poses" / f"{SEQ}.txt")
    assert np.abs(online - offline).max() <= 1e-5
    # and the relative poses agree too (independent of the anchor)
    rel_on = np.linalg.solve(online[:-1], online[1:])
    rel_off = np.linalg.solve(offline[:-1], offline[1:])
    assert np.abs(rel_on - rel_off).max() <= 1e-5

    # without a reset the memory carries on: frame 0 after frame 20 is not a fresh start
    carried = odo.step(seq08.scan(0), seq08.image(0))  # the calib given once is kept
    assert not np.allclose(carried, traj[-1])
    odo.reset()
    assert odo.trajectory.shape == (0, 4, 4)
    again = [odo.step(seq08.scan(i), seq08.image(i)) for i in range(3)]
    assert np.array_equal(again[0], np.eye(4))
    assert np.allclose(np.stack(again), traj[:3], rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- errors


def _unlabeled_root(world: dict[str, Path], root: Path, frames: int = 3) -> Path:
    """A KITTI root whose sequence 18 is the first frames of 08 without poses/18.txt."""
    src = world["kitti"] / "sequences" / SEQ
    dst = root / "sequences" / "18"
    (dst / "velodyne").mkdir(parents=True)
    (dst / "image_2").mkdir()
    for i in range(frames):
        shutil.copy(src / "velodyne" / f"{i:06d}.bin", dst / "velodyne")
        shutil.copy(src / "image_2" / f"{i:06d}.png", dst / "image_2")
    shutil.copy(src / "calib.txt", dst)
    (dst / "times.txt").write_text("".join((src / "times.txt").read_text().splitlines(True)[:frames]))
    (root / "poses").mkdir()
    assert not kitti.open_sequence(root, "18").labeled
    return root


def test_evaluate_on_an_unlabeled_sequence_is_a_config_error(ckpt, tiny_world, tmp_path, capsys):
    root = _unlabeled_root(tiny_world, tmp_path / "kitti")
    with pytest.raises(ConfigError, match="no ground truth"):
        evaluate(ckpt, ["18"], tmp_path / "out", kitti_root=root, progress=False)
    assert not (tmp_path / "out" / "metrics.json").exists()
    # the same from a sequences shard set of the unlabeled sequence
    write_shards(
        WriteConfig(root=str(root), sequences=["18"], out=str(tmp_path / "shards"), clip_len=4, kind="sequences"),
        progress=False,
    )
    with pytest.raises(ConfigError, match="no ground truth"):
        evaluate(ckpt, ["18"], tmp_path / "out2", shards=tmp_path / "shards", progress=False)
    # the CLI reports it as an error (exit status 2), no traceback
    rc = cli.main(
        [
            "evaluate",
            "--ckpt",
            str(ckpt),
            "--kitti-root",
            str(root),
            "--sequences",
            "18",
            "--out",
            str(tmp_path / "out3"),
            "--no-progress",
        ]
    )
    assert rc == 2 and "no ground truth" in capsys.readouterr().err


def test_evaluate_needs_exactly_one_source(ckpt, tiny_world, tmp_path):
    with pytest.raises(ConfigError, match="exactly one"):
        evaluate(ckpt, [SEQ], tmp_path / "both", kitti_root=tiny_world["kitti"], shards=tiny_world["val"])
    with pytest.raises(ConfigError, match="exactly one"):
        evaluate(ckpt, [SEQ], tmp_path / "neither")
    assert not (tmp_path / "both").exists() and not (tmp_path / "neither").exists()
    with pytest.raises(ConfigError, match="--setting"):
        evaluate(ckpt, [SEQ], tmp_path / "bad", kitti_root=tiny_world["kitti"], setting="20hz")
    # the CLI: argparse refuses both and neither
    for extra in (["--kitti-root", str(tiny_world["kitti"]), "--shards", str(tiny_world["val"])], []):
        with pytest.raises(SystemExit) as exc:
            cli.main(["evaluate", "--ckpt", str(ckpt), "--sequences", SEQ, "--out", str(tmp_path / "cli"), *extra])
        assert exc.value.code == 2


# ----------------------------------------------------------------------------- the KISS-ICP row


def direct_kiss_icp_camera_poses(seq: kitti.KittiSequence, root: Path) -> np.ndarray:
    """KISS-ICP 1.x run here on the velodyne files themselves (deskew off, 2-100 m, voxel
    max_range / 100), its LiDAR poses turned into camera-0 poses from the first GT pose."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import DataConfig, MappingConfig
    from kiss_icp.kiss_icp import KissICP

    odo = KissICP(
        KISSConfig(data=DataConfig(max_range=100.0, min_range=2.0, deskew=False), mapping=MappingConfig(voxel_size=1.0))
    )
    lidar = []
    for path in sorted((root / "sequences" / SEQ / "velodyne").glob("*.bin")):
        xyz = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        odo.register_frame(xyz, np.zeros(len(xyz)))
        lidar.append(odo.last_pose.copy())
    Tr = seq.calib.Tr
    return np.stack([seq.poses[0] @ Tr @ P @ np.linalg.inv(Tr) for P in lidar])


@pytest.mark.slow
def test_kiss_icp_row_equals_kiss_icp_run_on_the_scans(runs, seq08, tiny_world):
    out = runs.kiss
    direct = direct_kiss_icp_camera_poses(seq08, tiny_world["kitti"])
    row = read_pose_lines(out / "baselines" / "kiss_icp" / f"{SEQ}.txt")
    assert row.shape == direct.shape == (N_FRAMES, 4, 4)
    # the registration moved: not the zero-motion row (on this tiny 20 m world it lags the truth)
    assert np.linalg.norm(direct[-1, :3, 3] - direct[0, :3, 3]) > 0.5
    assert np.abs(row - direct).max() < 1e-6  # pose files print 9 significant digits
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc["baselines"]) == {"KISS-ICP"}  # only the rows asked for
    from dvlo4d.evaluation.report import evaluate_method

    mine = evaluate_method("direct", {SEQ: (seq08.poses, direct)}).sequences[SEQ]
    got = doc["baselines"]["KISS-ICP"]["sequences"][SEQ]
    assert got["ate_se3"]["rmse"] == pytest.approx(mine.ate_se3.rmse, abs=1e-5)
    assert got["rpe"]["trans_rmse"] == pytest.approx(mine.rpe.trans_rmse, abs=1e-5)
    table = (out / "table.md").read_text()
    assert "| KISS-ICP |" in table


def test_kiss_icp_row_is_skipped_with_one_line_without_the_package(ckpt, tiny_world, tmp_path, monkeypatch, caplog):
    import sys

    monkeypatch.setitem(sys.modules, "kiss_icp", None)  # import kiss_icp now raises ImportError
    with caplog.at_level("WARNING", logger="dvlo4d.evaluation.evaluate"):
        methods = evaluate(
            ckpt, [SEQ], tmp_path, shards=tiny_world["val"], baselines="zero-motion,kiss-icp", progress=False
        )
    assert [m.name for m in methods] == ["DVLO4D", "Zero motion"]
    lines = [r.getMessage() for r in caplog.records if "KISS-ICP" in r.getMessage()]
    assert len(lines) == 1 and "dvlo4d[baselines]" in lines[0]
    assert not (tmp_path / "baselines" / "kiss_icp").exists()


def test_baselines_flag_vocabulary(tmp_path, capsys):
    from dvlo4d.evaluation.baselines import parse_baselines

    assert parse_baselines(None) == parse_baselines("") == ()
    assert parse_baselines(True) == ("zero-motion", "mean-velocity")
    assert parse_baselines("kiss-icp,zero-motion") == ("zero-motion", "kiss-icp")
    with pytest.raises(ConfigError, match="unknown kiss"):
        parse_baselines("kiss")
    # metrics scores pose files: no scans, so kiss-icp there is a clear error
    rc = cli.main(["metrics", "--gt", str(tmp_path), "--est", str(tmp_path), "--baselines", "kiss-icp"])
    assert rc == 2 and "KISS-ICP needs the LiDAR scans" in capsys.readouterr().err
