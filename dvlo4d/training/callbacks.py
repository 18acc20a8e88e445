"""Checkpointing that survives pre-emption, full disks, time limits and DDP.

* :class:`AtomicCheckpointIO` writes every checkpoint with :func:`dvlo4d.runtime.files.atomic_write`
  (a temporary file in the target folder, fsynced and renamed over the target), so a reader never
  sees half a checkpoint; a failed
  write (full disk, I/O error) keeps the previous file (if there is one), logs the path and the
  OS error, and counts the failures in a row. The file gets the permissions of the process umask
  (as any other file the run writes).
* :class:`LastCheckpoint` writes ``last.ckpt`` every N training batches (a batch = B whole clips,
  so checkpoints fall on clip boundaries and the memory banks are empty there), after the last
  batch of every epoch and when training ends. Lightning 2.6 resumes a checkpoint taken after an
  epoch's last batch without training the next epoch; :func:`normalize_epoch_end_checkpoint`
  rewrites such a checkpoint's loop state into "epoch finished" on load. After every save all
  ranks agree whether the writes failed too often in a row (``trainer.max_failed_periodic_saves``
  for the periodic saves, ``trainer.max_failed_final_saves`` for the final, signal and data-stop
  saves) and then stop with a :class:`~dvlo4d.errors.CheckpointWriteError` (exit status 74). A
  data error that ends training (more corrupt clips than ``data.max_corrupt_fraction``) first
  writes ``last.ckpt`` at the batch it stopped at, where rank 0 is the one that met it (no
  collective: the other ranks may be inside one).
* :class:`PreemptionHandler` turns SIGUSR1/SIGUSR2/SIGTERM/SIGINT/SIGHUP into a flag (never saves inside
  the signal handler, which may interrupt any bytecode, a write included), and so does the end of the time budget
  ``trainer.max_time`` (one start's budget, counted from the first training batch, in elapsed time
  or, with ``trainer.max_time_clock=process``, in the training process's CPU time). At the next
  batch boundary all ranks reduce the flag, save ``last.ckpt`` together (once), rank 0 asks
  SLURM to requeue the job where the signal was SLURM's warning signal (SIGUSR1/SIGUSR2 of
  ``#SBATCH --signal``), and training stops; the process exits 0. Because the save happens
  inside the epoch, a resume continues at the exact next batch. A batch whose clips the network
  lost (the shard server unreachable for ``data.remote_retry_window_s``, see
  :mod:`dvlo4d.data.streaming`) raises the same flag: all ranks save and stop at its end, and
  ``dvlo4d fit`` then exits 75, the status the SLURM template requeues.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.plugins.io import TorchCheckpointIO

from dvlo4d.errors import CheckpointWriteError, ConfigError, DataFormatError, RemoteUnavailableError
from dvlo4d.runtime.files import atomic_write
from dvlo4d.training.watchdog import LoaderWatchdog

log = logging.getLogger(__name__)


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete the ``.<name>.*.tmp`` files a killed checkpoint write left in ``folder``; returns
    them. Call only while no rank is writing (at start-up)."""
    stale = sorted(Path(folder).glob(".*.ckpt.*.tmp"))
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def os_error_text(exc: OSError) -> str:
    """``ENOSPC: No space left on device``: the symbolic errno and the OS's words."""
    name = errno.errorcode.get(exc.errno or 0, "")
    words = exc.strerror or str(exc)
    return f"{name}: {words}" if name else words


def loader_worker_died(exc: BaseException) -> bool:
    """Whether ``exc`` is torch's report of a DataLoader worker that died (killed by a signal,
    e.g. the out-of-memory killer's SIGKILL, or exited without a word)."""
    return isinstance(exc, RuntimeError) and "DataLoader worker (pid" in str(exc)


def os_error_of(exc: BaseException) -> OSError | None:
    """``exc`` if it is an OSError, else the OSError it was raised while handling, if any: a
    write that fails inside torch.save (EFBIG past a file-size limit, EIO) surfaces as the zip
    writer's ``RuntimeError: ... unexpected pos`` with the OSError as its context."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def write_checkpoint_file(checkpoint: dict[str, Any], f: Any) -> None:
    """The bytes of one checkpoint into the open file ``f`` (one place to fail, for tests)."""
    torch.save(checkpoint, f)


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` to a temporary file, fsync, then ``os.replace`` onto the target. A failed
    write is logged and counted (``failed_saves`` in all, ``failures_in_a_row`` since the last
    good write, ``last_failure`` the path and OS error), never raised: :class:`LastCheckpoint`
    decides, on all ranks together, when the failures stop the run."""

    def __init__(self) -> None:
        super().__init__()
        self.failed_saves = 0
        self.failures_in_a_row = 0
        self.last_failure = ""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None) -> None:
        path = Path(path)
        try:
            with atomic_write(path) as f:
                write_checkpoint_file(checkpoint, f)
        except (OSError, RuntimeError) as exc:
            cause = os_error_of(exc)
            if cause is None:
                raise
            self._failed(path, cause)
            return
        self.failures_in_a_row = 0

    def _failed(self, path: Path, exc: OSError) -> None:
        self.failed_saves += 1
        self.failures_in_a_row += 1
        kept = "the previous file is kept" if path.is_file() else "there is no previous file"
        self.last_failure = f"{path}: {os_error_text(exc)}; {kept}"
        log.error(
            "checkpoint write failed: %s (%d failed in a row, %d in all)",
            self.last_failure,
            self.failures_in_a_row,
            self.failed_saves,
        )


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
        if (
            key.startswith("epoch_loop.")
            and not key.startswith("epoch_loop.val_loop")
            and isinstance(value, dict)
            and "current" in value
        ):
            value["current"] = {k: 0 for k in value["current"]}
            if "is_last_batch" in value:
                value["is_last_batch"] = False
    # saved in on_train_batch_end, before Lightning counted that batch; Lightning adds it back on
    # a mid-epoch restart but not at a finished epoch's (the logged train/batch lost one)
    counters = fit_loop.get("epoch_loop.state_dict", {})
    if "_batches_that_stepped" in counters:
        counters["_batches_that_stepped"] += 1
    position = {"epoch": done, "batches_done": 0}
    loaders = fit_loop.get("state_dict", {}).get("combined_loader")
    if loaders:
        fit_loop["state_dict"]["combined_loader"] = [dict(position) for _ in loaders]
    for key, value in checkpoint.items():
        if isinstance(value, dict) and set(value) == {"epoch", "batches_done"}:  # datamodule state
            checkpoint[key] = dict(position)
    checkpoint["epoch"] = done


class LastCheckpoint(L.Callback):
    """Write ``dirpath/last.ckpt`` at the first batch end at or past every ``every_n_steps``
    optimizer steps (a batch of one clip makes one step per sub-clip group, so a save can only
    land between batches, where a resume is exact), every ``every_n_batches`` training batches,
    after the last batch of every epoch, and at the end of training (all ranks call ``save_checkpoint``; only
    rank 0 writes). ``max_failed_periodic`` / ``max_failed_final``: the failed writes in a row
    at which a periodic / a final (signal, data-stop) save stops the run (module docstring)."""

    def __init__(
        self,
        dirpath: str | os.PathLike,
        every_n_steps: int = 0,
        every_n_batches: int = 0,
        max_failed_periodic: int = 3,
        max_failed_final: int = 1,
    ):
        if min(max_failed_periodic, max_failed_final) < 1:
            raise ConfigError(
                f"trainer.max_failed_periodic_saves and trainer.max_failed_final_saves must be >= 1, "
                f"got {max_failed_periodic}, {max_failed_final}"
            )
        self.path = Path(dirpath) / "last.ckpt"
        self.every_n_steps, self.every_n_batches = every_n_steps, every_n_batches
        self.max_failed_periodic, self.max_failed_final = int(max_failed_periodic), int(max_failed_final)
        self.frozen = False  # set after a pre-emption save: later hooks must not overwrite it
        self.saves = 0  # calls that wrote (or tried to write) last.ckpt
        self._batches = 0
        self._saved_step = 0  # global_step of the last save, or of this start's first batch

    def save(self, trainer: L.Trainer, final: bool = False) -> None:
        """Write ``last.ckpt`` (every rank calls this at the same point); ``final``: a save that
        ends the start, held to ``max_failed_final``."""
        if self.frozen:
            return
        trainer.save_checkpoint(self.path, weights_only=False)  # the full state: loops, optimizer
        self._saved_step = trainer.global_step
        self.saves += 1
        self._check_writes(trainer, self.max_failed_final if final else self.max_failed_periodic)

    def _check_writes(self, trainer: L.Trainer, limit: int) -> None:
        """Stop the run, on every rank, when rank 0's writes failed ``limit`` times in a row."""
        io = trainer.strategy.checkpoint_io
        failing = isinstance(io, AtomicCheckpointIO) and io.failures_in_a_row >= limit
        if not trainer.strategy.reduce_boolean_decision(failing, all=False):
            return
        what = io.last_failure if isinstance(io, AtomicCheckpointIO) and io.last_failure else f"{self.path} (rank 0)"
        count = io.failures_in_a_row if isinstance(io, AtomicCheckpointIO) else limit
        raise CheckpointWriteError(
            f"checkpoint writes failed {count} time(s) in a row (limit {limit}: trainer.max_failed_periodic_saves / "
            f"trainer.max_failed_final_saves): {what}. Free space or fix the storage, then resume with "
            f"run.ckpt_path=last"
        )

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._saved_step = trainer.global_step  # a resume counts from the step it restored

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        self._batches += 1
        periodic = self.every_n_batches > 0 and self._batches % self.every_n_batches == 0
        if self.every_n_steps > 0:  # a multiple of every_n_steps passed since the last save
            periodic |= trainer.global_step // self.every_n_steps > self._saved_step // self.every_n_steps
        if periodic or last_batch(trainer):
            self.save(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.save(trainer, final=True)

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        """A data error or a killed loader worker ended training: write ``last.ckpt`` at this batch
        first (rank 0 alone, without the barrier of ``trainer.save_checkpoint``: other ranks may
        be inside a collective). Not during validation: the epoch's last batch already saved."""
        data_stop = isinstance(exception, DataFormatError) or loader_worker_died(exception)
        if not data_stop or self.frozen or self._batches == 0:
            return
        if not (trainer.training and trainer.is_global_zero):
            return
        log.warning("training stops (%s): saving %s first", str(exception).splitlines()[0][:200], self.path)
        checkpoint = trainer._checkpoint_connector.dump_checkpoint(weights_only=False)
        trainer.strategy.checkpoint_io.save_checkpoint(checkpoint, self.path)
        self.saves += 1
        self.frozen = True


PREEMPTION_SIGNALS = (signal.SIGUSR1, signal.SIGUSR2, signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
# SLURM's warning signals (``#SBATCH --signal=USR2@180``; USR1 is Lightning's and sbatch's usual
# choice): the job is about to end and should come back. SIGTERM (scancel, pre-emption's own
# kill), SIGINT (Ctrl-C) and SIGHUP (the terminal of an interactive fit closed, an ssh session
# dropped) mean "stop": save, but do not requeue.
REQUEUE_SIGNALS = (signal.SIGUSR1, signal.SIGUSR2)


CLOCKS = {"wall": time.monotonic, "process": time.process_time}  # trainer.max_time_clock


class PreemptionHandler(L.Callback):
    """Flag-then-save pre-emption, time budget and network stops.

    ``installed()`` (a context manager around ``trainer.fit``) installs the handlers for the whole
    fit, so a signal during set-up is not lost either; Lightning installs its own SIGTERM handler
    just before training (it kills the DDP children and broadcasts from inside the handler, a
    collective that can deadlock), so ``on_train_start`` puts ours back. A second SIGINT raises
    KeyboardInterrupt (Ctrl-C twice: stop without waiting for the batch)."""

    def __init__(
        self,
        last: LastCheckpoint,
        signals: tuple[int, ...] = PREEMPTION_SIGNALS,
        requeue: bool | None = None,
        max_time: timedelta | None = None,
        clock: str = "wall",
        watchdog: LoaderWatchdog | None = None,
    ):
        self.last = last
        self.watchdog = watchdog  # armed by a signal: a loader stuck in a fetch cannot delay the exit forever
        self.signals = signals
        self.requeue = ("SLURM_JOB_ID" in os.environ) if requeue is None else requeue
        self.max_time = max_time
        self.requested = False
        self.received: list[int] = []  # signal numbers, in order of arrival
        self.reason: str | None = None  # why training stopped early ("signal SIGUSR2", "max_time", "network failure")
        self.wants_requeue = False  # a SIGUSR1/SIGUSR2 (or a direct request()) arrived
        self.network_failure: str | None = None  # what lost a batch's clips (this rank), see the module docstring
        self.stop_error: RemoteUnavailableError | None = None  # set on every rank after a network stop
        self._deadline: float | None = None
        # seconds; "process" counts the CPU time of every thread of this process (not its loader
        # workers), so that jobs sharing the cores do not eat the budget; replaceable (tests)
        self.clock = CLOCKS[clock]

    def request(self, signum: int | None = None, *_: Any) -> None:
        """Signal handler body (also callable directly): only sets a flag."""
        if signum == signal.SIGINT and signal.SIGINT in self.received:
            raise KeyboardInterrupt  # the second Ctrl-C
        if signum is not None:
            self.received.append(int(signum))
            if self.watchdog is not None:
                self.watchdog.arm(f"signal {signal.Signals(signum).name}")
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

    def _note_network_loss(self, batch: Any) -> None:
        read = getattr(batch, "read", None)  # a ClipBatch's or PaddingBatch's ReadReport
        if read is not None and read.network_lost_keys and self.network_failure is None:
            self.network_failure = read.network_error or "the shard server cannot be reached"

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        # every rank takes part in the reduction, so every rank saves and stops at the same batch
        if self.last.frozen:
            return
        self._note_network_loss(args[2] if len(args) > 2 else None)
        stop = self.requested or self._out_of_time() or self.network_failure is not None
        if not trainer.strategy.reduce_boolean_decision(stop, all=False):
            return  # one collective per batch; the rest only when stopping
        signalled = trainer.strategy.reduce_boolean_decision(self.requested, all=False)
        network = not signalled and trainer.strategy.reduce_boolean_decision(
            self.network_failure is not None, all=False
        )
        names = [signal.Signals(s).name for s in self.received]
        self.reason = (
            f"signal {', '.join(names) or '(on another rank)'}"
            if signalled
            else "network failure"
            if network
            else "trainer.max_time"
        )
        if self.watchdog is not None:
            self.watchdog.disarm()  # the boundary is reached: the save may take its time
        log.warning("stopping (%s): saving %s", self.reason, self.last.path)
        self.last.save(trainer, final=True)
        self.last.frozen = True  # later hooks (epoch end, train end) must not overwrite it
        if network:
            self.stop_error = RemoteUnavailableError(
                f"{self.network_failure or 'the shard server cannot be reached (on another rank)'}; training "
                f"stopped at global step {trainer.global_step} with {self.last.path} saved. Exit status 75: "
                f"requeue the job as it is (conf/slurm/train.sbatch does), it resumes with run.ckpt_path=last"
            )
        trainer.should_stop = True
        if not last_batch(trainer):
            # Lightning validates when a val epoch stops early: minutes of a grace period, and a
            # mid-epoch metric; the resumed run validates this epoch at its end anyway
            trainer.limit_val_batches = 0
        if signalled and trainer.strategy.reduce_boolean_decision(self.wants_requeue, all=False):
            self._requeue(trainer)
        elif signalled and self.requeue:
            log.warning("stopped by %s: not requeueing (only SIGUSR1/SIGUSR2 ask for a requeue)", self.reason)

    def raise_stop_error(self) -> None:
        """After ``trainer.fit``: the error of a network stop, so that the command exits 75."""
        if self.stop_error is not None:
            raise self.stop_error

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
