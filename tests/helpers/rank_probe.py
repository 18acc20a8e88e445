"""A Lightning callback that lets a test see inside ``dvlo4d fit`` processes it started.

The multi-node tests start real ``dvlo4d fit`` processes (one per simulated node), so nothing of
theirs is in the test's memory. They add ``trainer.callbacks=[tests.helpers.rank_probe:RankProbe]`` and
set ``DVLO4D_PROBE_DIR``; every rank then rewrites ``$DVLO4D_PROBE_DIR/rank<global rank>.json``
at each event (so what got done before a hang shows):

* ``info``: what Lightning made of the environment: cluster environment class, global/local/node
  rank, world size, main address and port, run directory, pid;
* ``batches``: per training batch the clip keys, the rank-local loss (the value the module hands
  to ``log_dict``), the logged step loss (reduced across ranks) and the global step;
* ``saves``: every ``trainer.save_checkpoint`` call of this rank; ``writes``: every file this
  rank's checkpoint IO actually wrote;
* ``val``: the ``val/*`` metrics this rank holds after each validation;
* ``finished``: set in ``teardown``, i.e. the fit returned normally.

``DVLO4D_PROBE_PAUSE_AT=n`` makes every rank wait after its n-th training batch of this process
until ``$DVLO4D_PROBE_DIR/release`` exists (at most ``DVLO4D_PROBE_PAUSE_S``, default 60 s),
after writing ``paused<rank>``: the test signals the ranks while they wait, so the signal lands
at a known batch.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import lightning as L


def _number(value: Any) -> float | None:
    v = float(value)
    return None if math.isnan(v) else v


class RankProbe(L.Callback):
    """See the module docstring. Constructed without arguments (``trainer.callbacks``)."""

    def __init__(self) -> None:
        self.dir = Path(os.environ["DVLO4D_PROBE_DIR"])
        self.pause_at = int(os.environ.get("DVLO4D_PROBE_PAUSE_AT", 0))
        self.pause_s = float(os.environ.get("DVLO4D_PROBE_PAUSE_S", 60))
        self.record: dict[str, Any] = {
            "info": {},
            "batches": [],
            "saves": [],
            "writes": [],
            "val": [],
            "finished": False,
        }
        self._local: float | None = None
        self._rank = 0

    def _dump(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f".rank{self._rank}.json.tmp"
        tmp.write_text(json.dumps(self.record))
        os.replace(tmp, self.dir / f"rank{self._rank}.json")

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        env = trainer.strategy.cluster_environment
        self._rank = trainer.global_rank
        self.record["info"] = {
            "environment": type(env).__name__,
            "global_rank": trainer.global_rank,
            "local_rank": trainer.local_rank,
            "node_rank": trainer.node_rank,
            "world_size": trainer.world_size,
            "num_nodes": trainer.num_nodes,
            "devices_per_node": trainer.num_devices,
            "main_address": env.main_address,
            "main_port": env.main_port,
            "default_root_dir": str(Path(trainer.default_root_dir).resolve()),
            "pid": os.getpid(),
        }
        save = trainer.save_checkpoint

        def save_checkpoint(path: Any, *args: Any, **kwargs: Any) -> Any:
            self.record["saves"].append({"path": str(path), "global_step": trainer.global_step})
            self._dump()
            return save(path, *args, **kwargs)

        trainer.save_checkpoint = save_checkpoint  # an instance attribute in this process only
        io = trainer.strategy.checkpoint_io
        write = io.save_checkpoint

        def write_checkpoint(checkpoint: dict, path: Any, *args: Any, **kwargs: Any) -> Any:
            self.record["writes"].append({"path": str(path), "global_step": checkpoint["global_step"]})
            return write(checkpoint, path, *args, **kwargs)

        io.save_checkpoint = write_checkpoint
        self._dump()

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        original = pl_module.log_dict

        def log_dict(metrics: dict, *args: Any, **kwargs: Any) -> Any:
            if "train/loss" in metrics:
                self._local = float(metrics["train/loss"])
            return original(metrics, *args, **kwargs)

        pl_module.log_dict = log_dict

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        self.record["batches"].append(
            {
                "epoch": trainer.current_epoch,
                "batch_idx": batch_idx,
                "keys": list(batch.keys),
                "local_loss": self._local,
                "logged_step_loss": float(trainer.callback_metrics["train/loss_step"]),
                "global_step": trainer.global_step,
            }
        )
        self._local = None
        self._dump()
        if len(self.record["batches"]) == self.pause_at:
            (self.dir / f"paused{self._rank}").write_text(str(os.getpid()))
            deadline = time.monotonic() + self.pause_s
            while not (self.dir / "release").exists() and time.monotonic() < deadline:
                time.sleep(0.02)  # a signal arriving here runs its Python handler at once

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        metrics = {k: _number(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        self.record["val"].append({"epoch": trainer.current_epoch, "metrics": metrics})
        self._dump()

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self.record["finished"] = True
        self._dump()
