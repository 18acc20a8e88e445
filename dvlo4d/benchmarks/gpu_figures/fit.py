"""The training figures of :mod:`dvlo4d.benchmarks.gpu_figures`: a short ``dvlo4d fit`` of the
config on the world's shards (``trainer.max_time``, Lightning's validation off) in a child
process, with :class:`LoaderWait` measuring optimizer steps, sub-clip steps per second and the
loader's wait fraction (the share of the training wall time the loop spent waiting for the next
batch)."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

from dvlo4d.benchmarks.gpu_figures.child import dvlo4d
from dvlo4d.benchmarks.gpu_figures.timing_world import config, world_overrides
from dvlo4d.runtime.files import write_json

WAIT_ENV = "DVLO4D_LOADER_WAIT_OUT"  # where LoaderWait writes its figures (set by part_fit)


def _loader_wait_class() -> type:
    """:class:`LoaderWait`, built on first use (Lightning is imported only then, not by every
    ``dvlo4d`` command that lists the benchmarks)."""
    import lightning as L

    class LoaderWait(L.Callback):
        """Lightning callback (``trainer.callbacks``): the time from one training batch's end to
        the next one's start (the loop fetching a batch: the loader wait) against the wall time
        from the first batch's start to the last one's end; writes ``{batches, optimizer_steps,
        train_s, wait_s, wait_fraction, first_batch_wait_s}`` to the file named by
        ``$DVLO4D_LOADER_WAIT_OUT`` when training ends. The first batch's own wait (worker
        start-up) is reported apart."""

        def __init__(self) -> None:
            self.epoch0 = self.first = self.last_end = self.end = None
            self.wait_s, self.batches, self.first_wait = 0.0, 0, 0.0

        def on_train_epoch_start(self, trainer: Any, module: Any) -> None:
            if self.epoch0 is None:
                self.epoch0 = time.perf_counter()

        def on_train_batch_start(self, trainer: Any, module: Any, batch: Any, batch_idx: int) -> None:
            now = time.perf_counter()
            if self.first is None:
                self.first, self.first_wait = now, now - (self.epoch0 or now)
            elif self.last_end is not None:
                self.wait_s += now - self.last_end

        def on_train_batch_end(self, trainer: Any, module: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
            self.batches += 1
            self.last_end = self.end = time.perf_counter()

        def on_train_end(self, trainer: Any, module: Any) -> None:
            path = os.environ.get(WAIT_ENV)
            if not path or self.first is None or not trainer.is_global_zero:
                return
            train_s = (self.end or time.perf_counter()) - self.first
            write_json(
                path,
                {
                    "batches": self.batches,
                    "optimizer_steps": int(trainer.global_step),
                    "train_s": round(train_s, 3),
                    "wait_s": round(self.wait_s, 3),
                    "wait_fraction": round(self.wait_s / train_s, 4) if train_s > 0 else None,
                    "first_batch_wait_s": round(self.first_wait, 3),
                },
                indent=None,
            )

    LoaderWait.__module__ = __name__
    LoaderWait.__qualname__ = "LoaderWait"
    return LoaderWait


def __getattr__(name: str) -> Any:
    if name == "LoaderWait":
        cls = globals()["LoaderWait"] = _loader_wait_class()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _hms(seconds: float) -> str:
    s = max(int(round(seconds)), 1)
    return f"00:{s // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def part_fit(args: argparse.Namespace, world: dict, work: Path, seconds: float) -> dict:
    """``dvlo4d fit`` for ``seconds`` (``trainer.max_time``) with :class:`LoaderWait`."""
    cfg = config(args)
    accelerator = "cpu" if args.device == "cpu" else "gpu"
    wait = work / "loader_wait.json"
    wait.unlink(missing_ok=True)
    overrides = [
        *args.overrides,
        *world_overrides(world),
        f"run.root={work / 'runs'}",
        "run.name=gpu_figures_fit",
        f"trainer.accelerator={accelerator}",
        "trainer.devices=1",
        "trainer.max_epochs=100000",
        f"trainer.max_time={_hms(seconds)}",
        "trainer.check_val_every_n_epoch=100000",
        "trainer.limit_val_batches=0",
        "trainer.enable_progress_bar=false",
        "trainer.log_every_n_steps=1",
        "trainer.checkpoint_every_n_steps=0",
        f"trainer.callbacks=[{__name__}:LoaderWait]",
    ]
    if args.device.startswith("cuda:"):
        overrides.append(f"trainer.devices=[{args.device.split(':')[1]}]")
    t0 = time.perf_counter()
    status, _, err = dvlo4d(
        ["fit", "--config", args.config, *overrides], seconds + args.part_timeout, env={WAIT_ENV: str(wait)}
    )
    result: dict[str, Any] = {
        "status": status,
        "wall_s": round(time.perf_counter() - t0, 1),
        "max_time": _hms(seconds),
        "batch_size": int(cfg.data.batch_size),
        "global_batch_size": cfg.data.global_batch_size,
        "sub_clip_len": int(cfg.data.sub_clip_len),
        "num_workers": int(cfg.data.num_workers),
        "precision": str(cfg.trainer.precision),
    }
    if wait.is_file():
        result.update(json.loads(wait.read_text()))
        if result.get("train_s"):
            result["batches_per_s"] = round(result["batches"] / result["train_s"], 4)
    if status != 0:
        result["error"] = err.strip()[-800:]
    return result
