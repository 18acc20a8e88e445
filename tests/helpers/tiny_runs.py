"""Tiny training runs: overrides of conf/experiment/tiny.yaml for the tiny world, a batch cut to
one clip, an epoch over ready-made batches, and callbacks that record or pre-empt a run."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import lightning as L
import torch

from dvlo4d.data.clip_batch import ClipBatch
from dvlo4d.training.callbacks import PreemptionHandler
from tests.helpers.paths import REPO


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


def first_clip(batch: ClipBatch, sub_clip_len: int, pairs: int | None = None) -> ClipBatch:
    """A training batch cut to its first clip (B = 1 keeps a step cheap) and, with ``pairs``, to
    its first ``pairs`` pairs, with sub-clips of T_s."""
    cut = batch.select(slice(0, 1))
    if pairs is not None:  # per-frame tensors have T + 1 entries on dim 1, per-pair ones T
        frames = {k: getattr(cut, k)[:, : pairs + 1] for k in ("grids", "images", "lidar_to_image", "frame_index")}
        cut = dataclasses.replace(cut, **frames, rel_poses=cut.rel_poses[:, :pairs])
    return dataclasses.replace(cut, sub_clip_len=sub_clip_len)


class _Batches(torch.utils.data.Dataset):
    def __init__(self, batches: list[dict]) -> None:
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> dict:
        return self.batches[i]


def train_on(module, batches: list[ClipBatch]):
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


TINY = REPO / "conf" / "experiment" / "tiny.yaml"


class RecordSteps(L.Callback):
    """Per training batch: the clip keys, the logged sub-clip mean loss and the logged batch
    count (``train/batch``)."""

    def __init__(self) -> None:
        self.keys: list[list[str]] = []
        self.losses: list[float] = []
        self.batches: list[int] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.keys.append(list(batch.keys))
        self.losses.append(float(trainer.callback_metrics["train/loss_step"]))
        self.batches.append(int(trainer.callback_metrics["train/batch"]))


class PreemptAt(L.Callback):
    """Simulates the SLURM signal arriving while the n-th training batch of the run is processed."""

    def __init__(self, after_batches: int) -> None:
        self.after, self.seen = after_batches, 0

    def on_train_batch_start(self, trainer, *args) -> None:
        self.seen += 1
        if self.seen == self.after:
            next(c for c in trainer.callbacks if isinstance(c, PreemptionHandler)).request()
