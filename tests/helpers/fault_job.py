"""A training job that signals itself, for tests/training/test_signals.py (run as ``python -m tests.helpers.fault_job``).

    python -m tests.helpers.fault_job OUT.json PLAN TARGET FINAL key=value ...

``PLAN`` is a comma-separated list of ``SIGNAL@BATCH`` (e.g. ``SIGTERM@2,SIGUSR1@1``; may be
empty): the job calls ``fit`` once per entry, each with ``run.ckpt_path=last`` (a resume, or a
fresh start where the run has no checkpoint yet), and sends SIGNAL when the BATCH-th training batch of that start
begins; with ``FINAL=yes`` a last ``fit`` resumes and runs to the end.
``TARGET`` is ``group`` (``killpg``: the process, its loader workers and DDP ranks, as scancel or
a scheduler does) or ``self`` (this process only). Rank 0 writes, per start, the clip keys and
logged losses of every batch, how often ``last.ckpt`` was written and why training stopped.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import lightning as L

from dvlo4d.config import load_config
from dvlo4d.training.callbacks import LastCheckpoint, PreemptionHandler
from dvlo4d.training.train import fit

TINY = Path(__file__).resolve().parents[2] / "conf" / "experiment" / "tiny.yaml"


class SendSignal(L.Callback):
    """Send ``sig`` when batch ``at`` (1-based, of this start) begins; rank 0 (or every rank
    for ``target="self"`` with ``all_ranks``) sends. Also records keys and losses per batch."""

    def __init__(self, sig: int | None, at: int, target: str) -> None:
        self.sig, self.at, self.target, self.seen = sig, at, target, 0
        self.keys: list[list[str]] = []
        self.losses: list[float] = []
        self.val_batches = 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.seen += 1
        if self.sig is not None and self.seen == self.at and trainer.global_rank == 0:
            if self.target == "group":
                os.killpg(os.getpgrp(), self.sig)
            else:
                os.kill(os.getpid(), self.sig)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.keys.append(list(batch.keys))
        self.losses.append(float(trainer.callback_metrics["train/loss_step"]))

    def on_validation_batch_end(self, *args, **kwargs) -> None:
        self.val_batches += 1


def main(argv: list[str]) -> int:
    out, plan, target, final, overrides = Path(argv[0]), argv[1], argv[2], argv[3] == "yes", argv[4:]
    steps = [(getattr(signal, s.split("@")[0]), int(s.split("@")[1])) for s in plan.split(",") if s]
    starts = []
    for sig, at in [*steps, *([(None, 0)] if final else [])]:
        cfg = load_config(TINY, [*overrides, "run.ckpt_path=last"])  # the first start: fresh
        rec = SendSignal(sig, at, target)
        trainer, _ = fit(cfg, [rec])
        last = next(c for c in trainer.callbacks if isinstance(c, LastCheckpoint))
        handler = next(c for c in trainer.callbacks if isinstance(c, PreemptionHandler))
        starts.append(
            {
                "signal": signal.Signals(sig).name if sig else None,
                "keys": rec.keys,
                "losses": rec.losses,
                "saves": last.saves,
                "frozen": last.frozen,
                "val_batches": rec.val_batches,
                "reason": handler.reason,
                "received": [signal.Signals(s).name for s in handler.received],
                "global_step": trainer.global_step,
                "rank": trainer.global_rank,
                "world_size": trainer.world_size,
            }
        )
        out.with_name(f"{out.stem}.rank{trainer.global_rank}.json").write_text(json.dumps(starts))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
