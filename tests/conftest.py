"""Shared fixtures: paths to the real KITTI ground truth and a KITTI extrinsic."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
# Real KITTI ground truth 09/10 and example estimates, carried in the repo (source and licence:
# tests/fixtures/kitti_odom_metric/SOURCE.txt).
KITTI_METRIC_FIXTURE = REPO / "tests" / "fixtures" / "kitti_odom_metric"

# velodyne->cam0 "Tr" of KITTI odometry sequences 04-10 (data_odometry_calib.zip)
KITTI_TR_04_10 = np.array(
    [
        [-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03],
        [-6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02],
        [9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


@pytest.fixture(scope="session")
def kitti_fixture() -> Path:
    if not KITTI_METRIC_FIXTURE.is_dir():
        pytest.fail(f"KITTI metric fixture missing at {KITTI_METRIC_FIXTURE} (tests/fixtures/kitti_odom_metric in the repo)")
    return KITTI_METRIC_FIXTURE


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> dict[str, Path]:
    """A tiny synthetic KITTI root (train 00-01, held-out 08) and its clip / sequence shards."""
    pytest.importorskip("embreex")
    from dvlo4d.data.shards import WriteConfig, write_shards
    from dvlo4d.data.synth import generate_dataset

    root = tmp_path_factory.mktemp("tiny_world")
    kitti_root = root / "kitti"
    generate_dataset(kitti_root, preset="tiny", sequences=("00", "01"), frames=25, seed=3)
    generate_dataset(kitti_root, preset="tiny", sequences=("08",), frames=21, seed=4)
    train, val = root / "shards_train", root / "shards_val"
    write_shards(WriteConfig(root=str(kitti_root), sequences=["00", "01"], out=str(train), clip_len=4),
                 progress=False)
    write_shards(WriteConfig(root=str(kitti_root), sequences=["08"], out=str(val), clip_len=4,
                             kind="sequences"), progress=False)
    return {"kitti": kitti_root, "train": train, "val": val}


def tiny_overrides(world: dict[str, Path], run_root: Path, **extra: object) -> list[str]:
    """Overrides of conf/experiment/tiny.yaml for fast CPU tests on ``tiny_world``."""
    base = {
        "data.train_shards": world["train"], "data.val_shards": world["val"], "data.test_shards": world["val"],
        "data.train_sequences": "[00,01]", "data.val_sequences": "[08]", "data.test_sequences": "[08]",
        "data.clip_len": 4, "data.sub_clip_len": 2, "data.batch_size": 2, "data.num_workers": 0,
        "run.root": run_root, "trainer.max_epochs": 1, "trainer.log_every_n_steps": 1,
        "trainer.enable_progress_bar": False,
    }
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]
