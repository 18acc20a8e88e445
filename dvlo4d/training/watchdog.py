"""A signal is honoured even while the data loader is stuck.

:class:`~dvlo4d.training.callbacks.PreemptionHandler` saves at the next batch boundary after a
signal. A loader stuck in a fetch (a shard server trickling bytes, a hung file system) never
reaches one, and under SLURM the SIGKILL after ``KillWait`` would then find nothing saved and no
requeue asked for. :class:`LoaderWatchdog` knows when the loop waits for a batch (between the end
of one batch and the start of the next, in training and in validation); once a signal has arrived,
a wait longer than ``trainer.signal_grace_s`` ends the process with exit status 75 (requeue),
naming the signal and the checkpoint a resume will start from (``last.ckpt`` as last saved: a
batch boundary that is never reached cannot be saved). Time spent computing a batch, saving or
validating does not count: the boundary comes at its end.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import lightning as L

from dvlo4d.errors import EXIT_REQUEUE

log = logging.getLogger(__name__)


class LoaderWatchdog(L.Callback):
    """Exit 75 when, after a signal, the loop has waited more than ``grace_s`` for a batch."""

    def __init__(self, grace_s: float, checkpoint: str | os.PathLike, poll_s: float = 0.5):
        self.grace_s, self.checkpoint, self.poll_s = float(grace_s), Path(checkpoint), float(poll_s)
        self.waiting_since: float | None = None  # monotonic time the loop began to wait for a batch
        self._armed_at: float | None = None
        self._what = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __getstate__(self) -> dict[str, Any]:  # ddp_spawn pickles the callbacks: no thread, no event
        return {**self.__dict__, "_stop": None, "_thread": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._stop = threading.Event()

    # the loop's state: waiting for a batch, or not
    def _waiting(self, *_: Any) -> None:
        self.waiting_since = time.monotonic()

    def _busy(self, *_: Any) -> None:
        self.waiting_since = None

    on_train_epoch_start = on_train_batch_end = on_validation_epoch_start = on_validation_batch_end = _waiting
    on_train_batch_start = on_validation_batch_start = on_train_epoch_end = on_validation_epoch_end = _busy

    def arm(self, what: str) -> None:
        """A signal arrived (``what`` names it); safe to call from a signal handler."""
        if self.grace_s <= 0 or self._thread is not None:
            return
        self._armed_at, self._what = time.monotonic(), what
        self._thread = threading.Thread(target=self._watch, name="dvlo4d-loader-watchdog", daemon=True)
        self._thread.start()

    def disarm(self) -> None:
        """The boundary was reached (the save begins): nothing to watch any more."""
        self._stop.set()

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self.disarm()  # fit ended (saved or not): the exit is the command's own

    def _watch(self) -> None:
        while not self._stop.wait(self.poll_s):
            since = self.waiting_since
            if since is None or self._armed_at is None:
                continue
            waited = time.monotonic() - max(since, self._armed_at)
            if waited > self.grace_s:
                self._give_up(waited)
                return

    def _give_up(self, waited: float) -> None:
        saved = f"{self.checkpoint} as last saved" if self.checkpoint.is_file() else "none saved yet: it starts over"
        message = (
            f"{self._what}: the data loader delivered no batch for {waited:.0f} s after it "
            f"(trainer.signal_grace_s={self.grace_s:g}; a stalled shard server or file system?). Exiting "
            f"with status {EXIT_REQUEUE} (requeue) without a new checkpoint; a resume starts from {saved}"
        )
        log.error(message)
        print(f"dvlo4d fit: error: {message}", file=sys.stderr, flush=True)
        for handler in logging.getLogger().handlers:
            handler.flush()
        os._exit(EXIT_REQUEUE)
