"""Multi-camera end to end: synthetic ring-camera logs (Argoverse layout) -> shards -> training with
SQF over 7 cameras -> evaluation with the Argoverse ATE/RPE protocol -> the online API."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dvlo4d.config import load_config
from dvlo4d.data import argoverse as A
from dvlo4d.data.shards import ShardSet, WriteConfig, write_shards
from dvlo4d.metrics import ate, rpe
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.network import DVLO4D
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"
FRAMES = 9


@pytest.fixture(scope="module")
def ring_world(tmp_path_factory) -> dict[str, Path]:
    pytest.importorskip("embreex")
    from dvlo4d.data.synth import generate_dataset

    root = tmp_path_factory.mktemp("ring") / "argoverse"
    generate_dataset(
        root, preset="ring-tiny", sequences=("00", "01"), frames=FRAMES, seed=1, layout="argoverse", split="train1"
    )
    generate_dataset(
        root, preset="ring-tiny", sequences=("05",), frames=FRAMES, seed=2, layout="argoverse", split="val"
    )
    train, val = root.parent / "shards_train", root.parent / "shards_val"
    write_shards(WriteConfig(str(root), [], str(train), 4, dataset="argoverse", split="train"), progress=False)
    write_shards(
        WriteConfig(str(root), [], str(val), 4, kind="sequences", dataset="argoverse", split="val"), progress=False
    )
    return {"root": root, "train": train, "val": val}


@pytest.fixture(scope="module")
def ring_ckpt(ring_world, tmp_path_factory) -> Path:
    from dvlo4d.training.train import fit, run_dir

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    world = {"train": ring_world["train"], "val": ring_world["val"]}
    cfg = load_config(
        TINY,
        tiny_overrides(
            world,
            tmp_path_factory.mktemp("ring_fit"),
            **{
                "run.name": "ring",
                "model.num_cameras": 7,
                "data.image_w": 96,
                "data.val_sequences": "[00]",
                "data.test_sequences": "[00]",
                "trainer.check_val_every_n_epoch": 100,
            },
        ),
    )
    fit(cfg)
    torch.set_num_threads(before)
    return run_dir(cfg) / "checkpoints" / "last.ckpt"


def test_ring_shards_hold_seven_cameras_indexed_by_log(ring_world):
    train = ShardSet(ring_world["train"])
    assert train.num_cameras == 7 and sorted(train.sequences) == ["00", "01"]
    assert [c.name for c in train.cameras("00")] == list(A.RING_CAMERAS)
    assert Path(train.sequences["00"]["source"]).name == "synth-1-00"
    raw = train.read_clip(train.clips[0])
    assert raw.num_cameras == 7 and all(len(frame) == 7 for frame in raw.images)


@pytest.mark.slow
def test_training_with_seven_cameras_then_argoverse_evaluation(ring_world, ring_ckpt, tmp_path):
    from dvlo4d.evaluation.evaluate import evaluate

    methods = evaluate(ring_ckpt, ["00"], tmp_path / "eval", shards=ring_world["val"], progress=False)
    table = (tmp_path / "eval" / "table.md").read_text()
    assert table.startswith("## Argoverse odometry: ATE [m] / RPE [m]") and "Mean on 00 ATE" in table
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    # the figures are those of the written trajectory against the log's own poses
    log = A.ArgoverseLog(
        ring_world["root"] / "val" / "synth-2-05", cameras=list(A.RING_CAMERAS), max_sync_offset_ms=16.7
    )
    gt = np.linalg.inv(log.poses[0]) @ log.poses  # ego poses relative to the first sweep (Tr = identity)
    est = np.loadtxt(tmp_path / "eval" / "poses" / "00.txt").reshape(-1, 3, 4)
    est = np.concatenate([est, np.tile([0.0, 0.0, 0.0, 1.0], (len(est), 1, 1))], 1)
    assert est.shape == (FRAMES, 4, 4) and np.allclose(est[0], np.eye(4))
    mean = metrics["mean_of_sequences"]
    assert mean["ate_se3"] == pytest.approx(ate(gt, est, "se3").rmse, rel=1e-6)
    assert mean["rpe_trans"] == pytest.approx(rpe(gt, est, 1).trans_rmse, rel=1e-6)
    assert methods[0].mean_ate == pytest.approx(mean["ate_se3"])


@pytest.mark.slow
def test_online_api_with_seven_images_matches_evaluate(ring_world, ring_ckpt, tmp_path):
    from dvlo4d.evaluation.evaluate import evaluate
    from dvlo4d.odometry import Odometry

    evaluate(ring_ckpt, ["00"], tmp_path / "eval", shards=ring_world["val"], progress=False)
    offline = np.loadtxt(tmp_path / "eval" / "poses" / "00.txt").reshape(-1, 3, 4)
    log = A.ArgoverseLog(
        ring_world["root"] / "val" / "synth-2-05", cameras=list(A.RING_CAMERAS), max_sync_offset_ms=16.7
    )
    odo = Odometry.from_checkpoint(ring_ckpt)
    calib = np.stack([c.lidar_to_image for c in log.camera_calibs])  # (7, 3, 4)
    for i in range(len(log)):
        odo.step(log.scan(i), [log.image(i, k) for k in range(7)], calib)
    assert np.abs(odo.trajectory[:, :3] - offline).max() < 1e-5
    with pytest.raises(ValueError, match="1 camera"):
        Odometry.from_checkpoint(ring_ckpt).step(log.scan(0), log.image(0, 0), calib[0])


def test_model_refuses_shards_with_another_camera_count(ring_world, tmp_path):
    from dvlo4d.errors import ConfigError
    from dvlo4d.training.train import fit

    world = {"train": ring_world["train"], "val": ring_world["val"]}
    cfg = load_config(
        TINY, tiny_overrides(world, tmp_path, **{"data.val_sequences": "[00]", "data.test_sequences": "[00]"})
    )
    with pytest.raises(ConfigError, match="7 camera"):
        fit(cfg)


def test_evaluate_refuses_a_checkpoint_of_another_camera_count_before_the_forward_pass(
    ring_ckpt, tiny_world, tmp_path, capsys
):
    """A 7-camera checkpoint on 1-camera shards died in SparseQueryFusion's forward
    (a traceback, exit 1); now one message names the checkpoint, the data and both counts."""
    from dvlo4d.cli import main as cli_main
    from dvlo4d.errors import EXIT_ERROR

    args = ["evaluate", "--ckpt", str(ring_ckpt), "--sequences", "08", "--out", str(tmp_path / "e"), "--no-progress"]
    for flag, data in (("--shards", tiny_world["val"]), ("--kitti-root", tiny_world["kitti"])):
        assert cli_main([*args, flag, str(data)]) == EXIT_ERROR
        err = capsys.readouterr().err
        assert f"{ring_ckpt} was trained with model.num_cameras=7, but {data} holds 1 camera(s)" in err, err
        assert "Traceback" not in err
    assert not (tmp_path / "e" / "metrics.json").exists()


def test_argoverse_paper_config_builds_and_runs_a_seven_camera_forward_pass():
    cfg = load_config(REPO / "conf" / "experiment" / "argoverse.yaml")
    assert cfg.model.num_cameras == 7 and cfg.data.image_scale == 0.25
    assert len(cfg.data.val_sequences) == 24 and cfg.data.val_sequences[-1] == "23"
    assert cfg.model.fov_up_deg == cfg.data.fov_up_deg and cfg.model.fov_down_deg == cfg.data.fov_down_deg
    torch.manual_seed(0)
    net = DVLO4D(cfg.model).eval()
    B, H, W = 1, cfg.data.grid_h, cfg.data.grid_w
    # a ring of points around the car on the cylindrical grid
    az = torch.linspace(-np.pi, np.pi, W)
    el = torch.deg2rad(torch.linspace(cfg.data.fov_up_deg, cfg.data.fov_down_deg, H))
    r = 12.0
    grid = torch.stack(
        [
            r * el.cos()[:, None] * az.cos()[None],
            r * el.cos()[:, None] * az.sin()[None],
            r * el.sin()[:, None].expand(H, W),
        ]
    )[None]  # (1, 3, H, W)
    log_h, log_w = 300, 480  # 1920 x 1200 ring images at image_scale 0.25
    images = torch.zeros(B, 7, 3, cfg.data.image_h, cfg.data.image_w)
    K = torch.tensor([[350.0, 0.0, 239.5], [0.0, 350.0, 149.5], [0.0, 0.0, 1.0]])
    l2i = []
    for k in range(7):
        yaw = 2 * np.pi * k / 7
        R = torch.tensor(
            [[np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0], [np.cos(yaw), np.sin(yaw), 0.0]], dtype=torch.float32
        )  # ego -> camera (x right, y down, z forward)
        l2i.append(K @ torch.cat([R, torch.zeros(3, 1)], 1))
    l2i = torch.stack(l2i)[None]  # (1, 7, 3, 4)
    size = torch.tensor([[[log_h, log_w]] * 7])
    with torch.no_grad():
        frame = FrameInputs(grid, images, l2i, size)
        out = net(frame, frame, net.init_memory(B))
    assert out.q_re.shape == (B, 4) and torch.isfinite(out.t_re).all() and len(out.q) == 4
