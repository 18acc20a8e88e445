"""Training progress that reaches a log file, and the CPU thread rule of ``dvlo4d fit``.

* :class:`ProgressLines`: while ``fit`` trains with its output not on a terminal (piped to a file,
  a SLURM log) or without a progress bar, a line at the first optimizer step and then every
  ``every_s`` seconds (30) and every ``every_n_steps`` optimizer steps (0: off): step, batch,
  epoch, loss, pairs/s;
* :class:`CpuThreads`: ``trainer.cpu_threads=0`` on a CPU run sets torch's threads by the rule
  of :mod:`dvlo4d.runtime.threads` for the batch it trains (a count > 0 is set by ``fit`` itself).

:func:`runtime_callbacks` gives both callbacks to :func:`dvlo4d.training.train.build_trainer`.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

import lightning as L

from dvlo4d.runtime.progress import clock_text, is_terminal


class ProgressLines(L.Callback):
    """Plain training progress lines (module docstring), rank 0 only; ``force`` prints them even
    on a terminal with a bar."""

    def __init__(
        self,
        every_s: float = 30.0,
        every_n_steps: int = 0,
        stream: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
        force: bool = False,
    ):
        self.every_s, self.every_n_steps = every_s, every_n_steps
        self.stream, self.clock, self.force = stream, clock, force
        self.enabled = True
        self.lines: list[str] = []
        self._start = self._last = 0.0
        self._pairs = 0  # since the last line
        self._last_step = 0
        self._said_first = False

    def _out(self) -> TextIO:
        return sys.stdout if self.stream is None else self.stream

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        bar = trainer.progress_bar_callback
        bar_on = bar is not None and getattr(bar, "is_enabled", False)
        self.enabled = trainer.is_global_zero and (self.force or not bar_on or not is_terminal(self._out()))
        self._start = self._last = self.clock()
        self._last_step = int(trainer.global_step)

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if not self.enabled:
            return
        rel = getattr(batch, "rel_poses", None)  # (B, T, 4, 4) of a ClipBatch
        if rel is not None:
            self._pairs += int(rel.shape[0]) * int(rel.shape[1])
        now, step = self.clock(), int(trainer.global_step)
        due = (
            not self._said_first
            or now - self._last >= self.every_s
            or (self.every_n_steps > 0 and step // self.every_n_steps > self._last_step // self.every_n_steps)
        )
        if due and step > 0:
            self._say(trainer, now, step, batch_idx)

    def _say(self, trainer: L.Trainer, now: float, step: int, batch_idx: int) -> None:
        metrics = trainer.callback_metrics
        loss = next((float(metrics[k]) for k in ("train/loss_step", "train/loss") if k in metrics), math.nan)
        rate = self._pairs / (now - self._last) if now > self._last else 0.0
        total = trainer.num_training_batches
        of = f"/{total}" if isinstance(total, int) else ""
        batches = getattr(trainer.fit_loop.epoch_loop, "_batches_that_stepped", None)
        # Lightning counts the batch after this hook: the one ending now is batches + 1
        line = (
            f"[fit] step {step} (batch {batches + 1 if batches is not None else '?'}, epoch {trainer.current_epoch} "
            f"batch {batch_idx + 1}{of}): loss {loss:.4f}, {rate:.1f} pairs/s, "
            f"{clock_text(now - self._start)} elapsed"
        )
        print(line, file=self._out(), flush=True)
        self.lines.append(line)
        self._said_first, self._last, self._pairs, self._last_step = True, now, 0, step


class CpuThreads(L.Callback):
    """``trainer.cpu_threads=0`` on a CPU: the :mod:`dvlo4d.runtime.threads` rule for the training batch,
    set at the start of ``fit`` (the model and the ranks known), one line on rank 0."""

    def __init__(self, say: Callable[[str], None] | None = None):
        self.say = say
        self.choice = None

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        cfg = getattr(pl_module, "cfg", None)
        if stage != "fit" or cfg is None or int(cfg.trainer.cpu_threads) > 0:
            return
        if trainer.strategy.root_device.type != "cpu":
            return
        from dvlo4d.runtime.threads import use_threads

        ranks = max(1, trainer.world_size // max(1, trainer.num_nodes))
        say = self.say or (lambda line: print(f"[fit] {line}", flush=True))
        self.choice = use_threads(
            cfg.data,
            int(cfg.data.batch_size),
            0,
            ranks,
            say=say if trainer.is_global_zero else None,
            cameras=int(cfg.model.num_cameras),
        )


def runtime_callbacks(cfg: Any) -> list[L.Callback]:
    """The callbacks every ``fit`` gets from this module: the CPU thread rule, progress lines."""
    return [CpuThreads(), ProgressLines()]
