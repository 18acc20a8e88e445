"""Progress lines where no terminal shows a bar (dvlo4d/training/runtime_callbacks.py), with an injected clock."""

from __future__ import annotations

import io
from types import SimpleNamespace

import torch

from dvlo4d.runtime.progress import Ticker
from dvlo4d.training.runtime_callbacks import ProgressLines
from tests.helpers.batches import clip_batch


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_phase_says_its_progress_every_ten_seconds_and_nothing_when_short():
    clock, said = Clock(), []
    quick = Ticker("[evaluate] sequence 20", 100, say=said.append, clock=clock)
    for _ in range(10):
        clock.t += 0.5
        quick.update(10)
    quick.finish()
    assert said == []  # 5 s: silent
    slow = Ticker("[evaluate] sequence 21", 100, say=said.append, clock=clock)
    for _ in range(10):
        clock.t += 4.0
        slow.update(10)
    slow.finish()
    assert len(said) == 3 + 1  # at 12, 24, 36 s (every >= 10 s) and at the end
    assert said[0] == "[evaluate] sequence 21: 30/100 pairs (30 %), 2.50 pairs/s, 0:12 elapsed, ~0:28 left"
    assert said[-1].startswith("[evaluate] sequence 21: 100/100 pairs (100 %)")


def test_fit_piped_to_a_file_gets_a_line_at_the_first_step_and_every_30_s():
    clock, out = Clock(), io.StringIO()  # a StringIO is no terminal
    lines = ProgressLines(every_s=30.0, stream=out, clock=clock)
    loop = SimpleNamespace(_batches_that_stepped=0)
    trainer = SimpleNamespace(
        progress_bar_callback=None,
        is_global_zero=True,
        global_step=0,
        current_epoch=0,
        num_training_batches=18,
        callback_metrics={"train/loss_step": torch.tensor(0.25)},
        fit_loop=SimpleNamespace(epoch_loop=loop),
    )
    lines.on_train_start(trainer, None)
    batch = clip_batch(8, 8)  # 8 clips of 8 pairs
    for i in range(10):
        clock.t += 8.0  # one batch every 8 s: 8 pairs/s
        trainer.global_step += 3
        lines.on_train_batch_end(trainer, None, None, batch, i)
        loop._batches_that_stepped += 1
    said = out.getvalue().splitlines()
    assert said[0] == "[fit] step 3 (batch 1, epoch 0 batch 1/18): loss 0.2500, 8.0 pairs/s, 0:08 elapsed"
    assert [s.split()[2] for s in said] == ["3", "15", "27"]  # then at 32 s and 64 s past the first line
