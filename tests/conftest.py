"""Shared fixtures: paths to the real KITTI ground truth and a KITTI extrinsic."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.helpers.paths import KITTI_METRIC_FIXTURE


@pytest.fixture(scope="session")
def kitti_fixture() -> Path:
    if not KITTI_METRIC_FIXTURE.is_dir():
        pytest.fail(
            f"KITTI metric fixture missing at {KITTI_METRIC_FIXTURE} (tests/fixtures/kitti_odom_metric in the repo)"
        )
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
    write_shards(WriteConfig(root=str(kitti_root), sequences=["00", "01"], out=str(train), clip_len=4), progress=False)
    write_shards(
        WriteConfig(root=str(kitti_root), sequences=["08"], out=str(val), clip_len=4, kind="sequences"), progress=False
    )
    return {"kitti": kitti_root, "train": train, "val": val}


@pytest.fixture
def one_thread():
    """As tiny.yaml's trainer.cpu_threads: 1 (far faster for tiny CPU steps than torch's default)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
