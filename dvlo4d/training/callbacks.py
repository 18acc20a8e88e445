"""Checkpointing that survives pre-emption, full disks, time limits and DDP.

* :class:`AtomicCheckpointIO` writes every checkpoint to a temporary file in the target folder,
  fsyncs it and renames it over the target, so a reader never sees half a checkpoint; a failed
  write (full disk, I/O error) keeps the previous file, warns, counts and lets training go on.
  The file gets the permissions of the process umask (as any other file the run writes).
* :class:`LastCheckpoint` writes ``last.ckpt`` every N training batches (a batch = B whole clips,
  so checkpoints fall on clip boundaries and the memory banks are empty there), after the last
  batch of every epoch and when training ends. Lightning 2.6 resumes a checkpoint taken after an
  epoch's last batch without training the next epoch; :func:`normalize_epoch_end_checkpoint`
  rewrites such a checkpoint's loop state into "epoch finished" on load.
* :class:`PreemptionHandler` turns SIGUSR1/SIGUSR2/SIGTERM/SIGINT into a flag (never saves inside
  the signal handler: framework_pitfalls.md 7.2), and so does the end of the time budget
  ``trainer.max_time`` (one start's budget, counted from the first training batch). At the next
  batch boundary all ranks reduce the flag, save ``last.ckpt`` together (once), rank 0 asks
  SLURM to requeue the job where the signal was SLURM's warning signal (SIGUSR1/SIGUSR2 of
  ``#SBATCH --signal``), and training stops; the process exits 0. Because the save happens
  inside the epoch, a resume continues at the exact next batch.
"""
from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import tempfile
import time
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Any, Iterator

import lightning as L
import torch
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.plugins.io import TorchCheckpointIO

log = logging.getLogger(__name__)


def current_umask() -> int:
    """The process umask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete the ``.<name>.*.tmp`` files a killed checkpoint write left in ``folder``; returns
    them. Call only while no rank is writing (at start-up)."""
    stale = sorted(Path(folder).glob(".*.ckpt.*.tmp"))
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` to a temporary file, fsync, then ``os.replace`` onto the target."""

    def __init__(self) -> None:
        super().__init__()
        self.failed_saves = 0
        self.mode = 0o666 & ~current_umask()  # mkstemp creates 0600: others on a cluster could not read it

    def save_checkpoint(self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, self.mode)
            os.replace(tmp, path)
        except OSError as exc:
            self.failed_saves += 1
            Path(tmp).unlink(missing_ok=True)
            log.error("checkpoint write to %s failed (%s); the previous file is kept (%d failed saves)",
                      path, exc, self.failed_saves)


def last_batch(trainer: L.Trainer) -> bool:
    """Whether the batch that just ended is the last of its epoch."""
    return bool(trainer.fit_loop.epoch_loop.batch_progress.is_last_batch)


def epoch_finished_in_batch_loop(trainer: L.Trainer) -> bool:
    """True after the last batch of an epoch, before Lightning marks the epoch complete."""
    progress = trainer.fit_loop.epoch_progress.current
    return last_batch(trainer) and progress.started > progress.completed


def normalize_epoch_end_checkpoint(checkpoint: dict[str, Any]) -> None:
    """Rewrite, in place, a checkpoint taken after an epoch's last batch (flagged by
    ``dvlo4d_epoch_finished`` at save time) into the loop state of a finished epoch, so that
    Lightning resumes with the next epoch instead of an empty one. The data position moves to
    the next epoch's start. Validation of that epoch, if any, is not replayed."""
    if not checkpoint.pop("dvlo4d_epoch_finished", False):
        return
    fit_loop = checkpoint["loops"]["fit_loop"]
    epochs = fit_loop["epoch_progress"]
    done = epochs["current"]["completed"] + 1
    epochs["current"] = {k: done for k in epochs["current"]}
    epochs["total"] = {k: epochs["total"]["completed"] + 1 for k in epochs["total"]}
    for key, value in fit_loop.items():
        if key.startswith("epoch_loop.") and not key.startswith("epoch_loop.val_loop") \
                and isinstance(value, dict) and "current" in value:
            value["current"] = {k: 0 for k in value["current"]}
            if "is_last_batch" in value:
                value["is_last_batch"] = False
    position = {"epoch": done, "batches_done": 0}
    loaders = fit_loop.get("state_dict", {}).get("combined_loader")
    if loaders:
        fit_loop["state_dict"]["combined_loader"] = [dict(position) for _ in loaders]
    for key, value in checkpoint.items():
        if isinstance(value, dict) and set(value) == {"epoch", "batches_done"}:  # datamodule state
            checkpoint[key] = dict(position)
    checkpoint["epoch"] = done


class LastCheckpoint(L.Callback):
    """Write ``dirpath/last.ckpt`` every ``every_n_batches`` training batches, after the last
    batch of every epoch, and at the end of training (all ranks call ``save_checkpoint``; only
    rank 0 writes)."""

    def __init__(self, dirpath: str | os.PathLike, every_n_batches: int = 0):
        self.path = Path(dirpath) / "last.ckpt"
        self.every_n_batches = every_n_batches
        self.frozen = False  # set after a pre-emption save: later hooks must not overwrite it
        self.saves = 0  # calls that wrote (or tried to write) last.ckpt
        self._batches = 0

    def save(self, trainer: L.Trainer) -> None:
        if not self.frozen:
            trainer.save_checkpoint(self.path, weights_only=False)  # the full state: loops, optimizer
            self.saves += 1

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        self._batches += 1
        periodic = self.every_n_batches > 0 and self._batches % self.every_n_batches == 0
        if periodic or last_batch(trainer):
            self.save(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.save(trainer)


PREEMPTION_SIGNALS = (signal.SIGUSR1, signal.SIGUSR2, signal.SIGTERM, signal.SIGINT)
# SLURM's warning signals (``#SBATCH --signal=USR2@180``; USR1 is Lightning's and sbatch's usual
# choice): the job is about to end and should come back. SIGTERM (scancel, pre-emption's own
# kill) and SIGINT (Ctrl-C) mean "stop": save, but do not requeue.
REQUEUE_SIGNALS = (signal.SIGUSR1, signal.SIGUSR2)


class PreemptionHandler(L.Callback):
    """Flag-then-save pre-emption and time budget (framework_pitfalls.md 7.3, "hardened").

    ``installed()`` (a context manager around ``trainer.fit``) installs the handlers for the whole
    fit, so a signal during set-up is not lost either; Lightning installs its own SIGTERM handler
    just before training (it kills the DDP children and broadcasts from inside the handler, a
    collective that can deadlock), so ``on_train_start`` puts ours back. A second SIGINT raises
    KeyboardInterrupt (Ctrl-C twice: stop without waiting for the batch)."""

    def __init__(self, last: LastCheckpoint, signals: tuple[int, ...] = PREEMPTION_SIGNALS,
                 requeue: bool | None = None, max_time: timedelta | None = None):
        self.last = last
        self.signals = signals
        self.requeue = ("SLURM_JOB_ID" in os.environ) if requeue is None else requeue
        self.max_time = max_time
        self.requested = False
        self.received: list[int] = []  # signal numbers, in order of arrival
        self.reason: str | None = None  # why training stopped early ("signal SIGUSR2", "max_time")
        self.wants_requeue = False  # a SIGUSR1/SIGUSR2 (or a direct request()) arrived
        self._deadline: float | None = None
        self.clock = time.monotonic  # seconds; replaceable (tests)

    def request(self, signum: int | None = None, *_: Any) -> None:
        """Signal handler body (also callable directly): only sets a flag."""
        if signum == signal.SIGINT and signal.SIGINT in self.received:
            raise KeyboardInterrupt  # the second Ctrl-C
        if signum is not None:
            self.received.append(int(signum))
        self.wants_requeue = self.wants_requeue or signum is None or signum in REQUEUE_SIGNALS
        self.requested = True

    def _install(self) -> None:
        for sig in self.signals:
            signal.signal(sig, self.request)

    @contextmanager
    def installed(self) -> Iterator[None]:
        """The handlers for the duration of the block (the previous ones restored after)."""
        previous: dict[int, Any] = {}
        try:
            for sig in self.signals:
                previous[sig] = signal.signal(sig, self.request)
        except ValueError:  # not the main thread (e.g. some notebook runners): no handler
            log.warning("cannot install signal handlers outside the main thread: pre-emption signals are not handled")
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        try:
            self._install()  # over Lightning's SIGTERM handler (see the class docstring)
        except ValueError:
            pass
        if self.max_time is not None:
            self._deadline = self.clock() + self.max_time.total_seconds()

    def _out_of_time(self) -> bool:
        return self._deadline is not None and self.clock() >= self._deadline

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        # every rank takes part in the reduction, so every rank saves and stops at the same batch
        if self.last.frozen:
            return
        if not trainer.strategy.reduce_boolean_decision(self.requested or self._out_of_time(), all=False):
            return  # one collective per batch; the rest only when stopping
        signalled = trainer.strategy.reduce_boolean_decision(self.requested, all=False)
        names = [signal.Signals(s).name for s in self.received]
        self.reason = f"signal {', '.join(names) or '(on another rank)'}" if signalled else "trainer.max_time"
        log.warning("stopping (%s): saving %s", self.reason, self.last.path)
        self.last.save(trainer)
        self.last.frozen = True  # later hooks (epoch end, train end) must not overwrite it
        trainer.should_stop = True
        if not last_batch(trainer):
            # Lightning validates when a val epoch stops early: minutes of a grace period, and a
            # mid-epoch metric; the resumed run validates this epoch at its end anyway
            trainer.limit_val_batches = 0
        if signalled and trainer.strategy.reduce_boolean_decision(self.wants_requeue, all=False):
            self._requeue(trainer)
        elif signalled and self.requeue:
            log.warning("stopped by %s: not requeueing (only SIGUSR1/SIGUSR2 ask for a requeue)", self.reason)

    def _requeue(self, trainer: L.Trainer) -> None:
        """``scontrol requeue`` (rank 0, after the checkpoint is on disk: requeueing a running job
        ends it), when running under SLURM."""
        if not (self.requeue and trainer.is_global_zero):
            return
        job = os.environ.get("SLURM_ARRAY_JOB_ID")
        job = f"{job}_{os.environ['SLURM_ARRAY_TASK_ID']}" if job else os.environ.get("SLURM_JOB_ID")
        if job and shutil.which("scontrol"):
            result = subprocess.run(["scontrol", "requeue", job], capture_output=True, text=True)
            log.warning("scontrol requeue %s: %s", job, "ok" if result.returncode == 0 else result.stderr)
        else:
            log.error("cannot requeue: no SLURM job id or no scontrol on PATH")
