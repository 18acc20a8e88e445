"""When ``last.ckpt`` is written: ``trainer.checkpoint_every_n_steps`` counts optimizer steps
(a batch of one clip makes one per sub-clip group, so a save lands at the first batch end at or
past each multiple), ``trainer.checkpoint_every_n_batches`` counts batches, and an epoch's last
batch always saves. A resume counts from the step it restored."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from dvlo4d.config import load_config
from dvlo4d.errors import ConfigError
from dvlo4d.training.callbacks import LastCheckpoint
from tests.helpers.paths import REPO


class FakeTrainer:
    """The two things the callback reads: ``global_step`` and the epoch loop's last-batch flag."""

    def __init__(self, global_step: int = 0):
        self.global_step = global_step
        self.progress = SimpleNamespace(is_last_batch=False)
        self.fit_loop = SimpleNamespace(epoch_loop=SimpleNamespace(batch_progress=self.progress))


def saved_steps(cb: LastCheckpoint, steps_per_batch: int, batches: int, start: int = 0, last_of_epoch=()):
    """Run ``batches`` batch ends of ``steps_per_batch`` optimizer steps each from ``start``;
    return the global steps at which ``last.ckpt`` was written."""
    trainer, saved = FakeTrainer(start), []

    def save(t, final=False):
        saved.append(t.global_step)
        cb._saved_step = t.global_step

    cb.save = save
    cb.on_train_start(trainer, None)
    for b in range(1, batches + 1):
        trainer.global_step += steps_per_batch
        trainer.progress.is_last_batch = b in last_of_epoch
        cb.on_train_batch_end(trainer)
    return saved


def test_every_n_steps_counts_optimizer_steps_not_batches(tmp_path):
    # 20 steps per batch (a 60-pair clip, T_s = 3): every 50 steps is a save every 2-3 batches
    cb = LastCheckpoint(tmp_path, every_n_steps=50)
    assert saved_steps(cb, 20, 10) == [60, 100, 160, 200]


def test_every_n_batches_keeps_the_old_meaning(tmp_path):
    cb = LastCheckpoint(tmp_path, every_n_batches=3)
    assert saved_steps(cb, 20, 10) == [60, 120, 180]


def test_epoch_ends_save_and_restart_the_count(tmp_path):
    cb = LastCheckpoint(tmp_path, every_n_steps=100)
    # the epoch ends after batch 4 (step 80): saved there; the next multiple, 100, at batch 5
    assert saved_steps(cb, 20, 6, last_of_epoch={4}) == [80, 100]


def test_a_resume_counts_from_the_restored_step(tmp_path):
    cb = LastCheckpoint(tmp_path, every_n_steps=100)
    assert saved_steps(cb, 20, 4, start=190) == [210]  # 200 is passed once, at 210; 300 not yet


def test_zero_turns_both_off_but_not_the_epoch_end(tmp_path):
    cb = LastCheckpoint(tmp_path)
    assert saved_steps(cb, 20, 5, last_of_epoch={5}) == [100]


@pytest.mark.parametrize("key", ["checkpoint_every_n_steps", "checkpoint_every_n_batches"])
def test_both_keys_are_validated(key):
    with pytest.raises(ConfigError, match=f"trainer.{key}"):
        load_config(REPO / "conf" / "experiment" / "tiny.yaml", [f"trainer.{key}=-1"])
