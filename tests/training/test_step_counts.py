"""One step count everywhere (optimizer steps) and one frame for every trajectory picture (camera 0, x/z)."""

from __future__ import annotations

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from dvlo4d.config import load_config
from dvlo4d.training.train import csv_metrics_files, fit, run_dir
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides


@pytest.fixture(scope="module")
def two_steps_per_batch(tiny_world, tmp_path_factory):
    """3 batches of clips of 4 pairs in sub-clips of 2: 2 optimizer steps per batch, one validation."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = load_config(
        REPO / "conf" / "experiment" / "tiny.yaml",
        tiny_overrides(
            tiny_world, tmp_path_factory.mktemp("steps"), **{"run.name": "steps", "trainer.limit_train_batches": 3}
        ),
    )
    try:
        trainer, _ = fit(cfg)
    finally:
        torch.set_num_threads(before)
    root = run_dir(cfg)
    folder = next(p.parent for p in root.rglob("events.out.tfevents.*"))
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    return trainer, events, root


@pytest.mark.slow
def test_tensorboard_scalars_and_images_of_one_validation_share_the_step(two_steps_per_batch):
    trainer, events, _ = two_steps_per_batch
    assert trainer.global_step == 6  # 3 batches x 2 optimizer steps: the batch count and the step differ
    scalars = {s.step for s in events.Scalars("val/t_rel_mean")} | {s.step for s in events.Scalars("val/rpe_t/08")}
    images = {i.step for i in events.Images("val/trajectory/08")}
    assert scalars == images == {6}


def test_training_scalars_are_keyed_by_the_optimizer_step_with_the_batch_beside(two_steps_per_batch):
    _, events, root = two_steps_per_batch
    loss = events.Scalars("train/loss_step")
    assert [s.step for s in loss] == [2, 4, 6]
    assert [(s.step, s.value) for s in events.Scalars("train/batch")] == [(2, 1.0), (4, 2.0), (6, 3.0)]
    assert {s.step for s in events.Scalars("train/loss_epoch")} == {6}
    import csv

    rows = [r for f in csv_metrics_files(root) for r in csv.DictReader(f.open())]
    assert {int(r["step"]) for r in rows if r.get("val/t_rel_mean")} == {6}
    assert sorted(int(r["step"]) for r in rows if r.get("train/loss_step")) == [2, 4, 6]


def test_trajectory_pictures_are_drawn_in_the_camera_frame():
    from dvlo4d.evaluation.viz import KITTI_AXES, camera_trajectory, plot_trajectory

    forward = np.repeat(np.eye(4)[None], 3, axis=0)
    forward[:, 0, 3] = [0.0, 1.0, 2.0]  # LiDAR x: forward
    forward[:, 1, 3] = [0.0, 0.5, 1.0]  # LiDAR y: left
    cam = camera_trajectory(forward)  # the KITTI axes without a Tr
    assert np.allclose(cam[:, 2, 3], [0.0, 1.0, 2.0]) and np.allclose(cam[:, 0, 3], [0.0, -0.5, -1.0])
    tr = KITTI_AXES.copy()
    tr[:3, 3] = [0.1, -0.2, 0.3]  # a lever arm: positions move with it, the path keeps its shape
    assert np.allclose(np.diff(camera_trajectory(forward, tr[:3])[:, 2, 3]), [1.0, 1.0])
    ax = plot_trajectory(cam, cam).axes[0]
    assert "camera 0" in ax.get_xlabel() and ax.get_xlabel().startswith("x") and ax.get_ylabel().startswith("z")
