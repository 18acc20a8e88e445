"""Shared fixtures: paths to the real KITTI ground truth and a KITTI extrinsic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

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


def tiny_overrides(world: dict[str, Path], run_root: Path, **extra: object) -> list[str]:
    """Overrides of conf/experiment/tiny.yaml for fast CPU tests on ``tiny_world``."""
    base = {
        "data.train_shards": world["train"],
        "data.val_shards": world["val"],
        "data.test_shards": world["val"],
        "data.train_sequences": "[00,01]",
        "data.val_sequences": "[08]",
        "data.test_sequences": "[08]",
        "data.clip_len": 4,
        "data.sub_clip_len": 2,
        "data.batch_size": 2,
        "data.num_workers": 0,
        "run.root": run_root,
        "trainer.max_epochs": 1,
        "trainer.log_every_n_steps": 1,
        "trainer.enable_progress_bar": False,
    }
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]


@pytest.fixture
def one_thread():
    """As tiny.yaml's trainer.cpu_threads: 1 (far faster for tiny CPU steps than torch's default)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def first_clip(batch: dict, sub_clip_len: int, pairs: int | None = None) -> dict:
    """A training batch cut to its first clip (B = 1 keeps a step cheap) and, with ``pairs``, to
    its first ``pairs`` pairs, with sub-clips of T_s."""
    B, T = batch["rel_poses"].shape[:2]
    cut = {
        k: v[:1] if (torch.is_tensor(v) or isinstance(v, (list, tuple))) and len(v) == B else v
        for k, v in batch.items()
    }
    if pairs is not None:  # per-frame tensors have T + 1 entries on dim 1, per-pair ones T
        cut = {
            k: v[:, : pairs + 1]
            if torch.is_tensor(v) and v.dim() > 1 and v.shape[1] == T + 1
            else v[:, :pairs]
            if torch.is_tensor(v) and v.dim() > 1 and v.shape[1] == T
            else v
            for k, v in cut.items()
        }
    return {**cut, "sub_clip_len": sub_clip_len}


class _Batches(torch.utils.data.Dataset):
    def __init__(self, batches: list[dict]) -> None:
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> dict:
        return self.batches[i]


def train_on(module, batches: list[dict]):
    """One epoch of ``module.training_step`` over ready-made batches (a real Lightning loop on the
    CPU, no logger, checkpoint or validation); returns the trainer."""
    import lightning as L

    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
    )
    trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader(_Batches(batches), batch_size=None))
    return trainer
