"""Pre-emption by signal, and the time budget. SIGTERM, SIGUSR1, SIGUSR2 and SIGINT, to the main process
or to the whole process group (loader workers and DDP ranks included, as scancel, a scheduler's
pre-emption or Ctrl-C deliver them): ``last.ckpt`` is written once, the job stops cleanly (exit
0), SLURM's warning signals requeue the job, and the resume is exact.

Each job is :mod:`tests.helpers.fault_job`: one process runs a chain of starts, each stopped by the next
signal of the plan, each a resume of the previous, and a last start runs to the end; the
concatenated per-step losses, clip keys and final weights must equal an uninterrupted run's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from dvlo4d.config import load_config
from dvlo4d.data.datamodule import TrainClipDataset, sequence_ids
from dvlo4d.data.shards import ShardSet
from dvlo4d.errors import ConfigError
from dvlo4d.training.callbacks import PreemptionHandler
from dvlo4d.training.train import fit, run_dir
from tests.helpers import fault_job
from tests.helpers.paths import REPO, free_port
from tests.helpers.tiny_runs import TINY, RecordSteps, tiny_overrides

SIGNALS = ("SIGTERM", "SIGUSR1", "SIGUSR2", "SIGINT", "SIGHUP")  # 5 stops + the last start: the 6 batches
# 6 batches of 2 clips in the epoch; workers on, so a group signal reaches a loader worker too
COMMON = {
    "trainer.max_epochs": 1,
    "trainer.deterministic": True,
    "trainer.check_val_every_n_epoch": 100,
    "trainer.checkpoint_every_n_steps": 0,
    "data.num_workers": 1,
}


def overrides(world, root: Path, name: str, **extra) -> list[str]:
    return tiny_overrides(world, root, **{"run.name": name, **COMMON, **extra})


@pytest.fixture(scope="module")
def straight(tiny_world, tmp_path_factory):
    """The uninterrupted run: per-batch keys and losses, final weights."""
    root = tmp_path_factory.mktemp("straight")
    cfg = load_config(TINY, overrides(tiny_world, root, "straight"))
    rec = RecordSteps()
    fit(cfg, [rec])
    weights = torch.load(run_dir(cfg) / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]
    return {"keys": rec.keys, "losses": rec.losses, "weights": weights}


def _assert_chain_is_exact(starts: list[dict], straight: dict, ckpt: Path, signals: tuple[str, ...] = SIGNALS) -> None:
    assert len(starts) == len(signals) + 1
    for start, sig in zip(starts, signals):
        assert start["signal"] == sig
        assert start["received"] == [sig]  # the main process saw it once, though the group got it
        assert start["reason"] == f"signal {sig}" and start["frozen"]
        assert start["saves"] == 1  # last.ckpt written once per stop
        assert len(start["keys"]) == 1  # stopped at the batch the signal arrived in
    final = starts[-1]
    assert final["signal"] is None and final["reason"] is None
    assert [k for s in starts for k in s["keys"]] == straight["keys"]
    assert np.allclose([x for s in starts for x in s["losses"]], straight["losses"], rtol=0, atol=1e-6)
    assert final["global_step"] == 2 * len(straight["keys"])
    got = torch.load(ckpt, weights_only=False)["state_dict"]
    assert max((got[k].double() - straight["weights"][k].double()).abs().max().item() for k in got) <= 1e-6


@pytest.mark.slow
def test_each_signal_to_the_process_group_saves_once_stops_cleanly_and_resumes_exactly(tiny_world, tmp_path, straight):
    """killpg (the job, its loader worker): before the fix the worker died of SIGTERM, exit 1."""
    out = tmp_path / "group.json"
    plan = ",".join(f"{s}@1" for s in SIGNALS)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tests.helpers.fault_job",
            str(out),
            plan,
            "group",
            "yes",
            *overrides(tiny_world, tmp_path, "group"),
        ],
        cwd=REPO,
        start_new_session=True,
        capture_output=True,
        text=True,
        timeout=420,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "killed by signal" not in proc.stderr
    starts = json.loads(out.with_name("group.rank0.json").read_text())
    assert len(starts) == len(SIGNALS) + 1
    _assert_chain_is_exact(starts, straight, tmp_path / "group" / "checkpoints" / "last.ckpt")


@pytest.mark.slow
def test_a_signal_to_the_main_process_saves_once_stops_cleanly_and_resumes_exactly(tiny_world, tmp_path, straight):
    """SIGTERM and SIGUSR1 to the main process alone (every signal reaches the group in the test
    above, through the same handler), with validation on."""
    out = tmp_path / "self.json"
    signals = ("SIGTERM", "SIGUSR1")
    plan = ",".join(f"{s}@1" for s in signals)
    # validation on: a stop must not run it (Lightning validates when a val epoch stops early)
    job = overrides(tiny_world, tmp_path, "self", **{"trainer.check_val_every_n_epoch": 1})
    assert fault_job.main([str(out), plan, "self", "yes", *job]) == 0
    starts = json.loads(out.with_name("self.rank0.json").read_text())
    _assert_chain_is_exact(starts, straight, tmp_path / "self" / "checkpoints" / "last.ckpt", signals)
    assert [s["val_batches"] for s in starts[:-1]] == [0] * len(signals) and starts[-1]["val_batches"] > 0


@pytest.mark.slow
@pytest.mark.timeout(900)  # two 2-rank jobs on a shared 2-core machine
def test_ddp_group_sigusr2_saves_once_requeues_once_and_resumes_at_the_next_batch(tiny_world, tmp_path):
    """2 gloo ranks launched like ``dvlo4d fit trainer.strategy=ddp`` (Lightning re-runs the
    command per rank), each with a loader worker; SIGUSR2 to the whole group under a SLURM job id,
    ``scontrol`` a stand-in that records its arguments."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    calls = tmp_path / "scontrol.log"
    (bin_dir / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> {calls}\n')
    (bin_dir / "scontrol").chmod(0o755)
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "SLURM_JOB_ID": "4242",
        "DVLO4D_DDP_TIMEOUT_S": "60",
        "OMP_NUM_THREADS": "1",
        "MASTER_ADDR": "127.0.0.1",
    }
    ddp = overrides(
        tiny_world, tmp_path, "ddp", **{"trainer.devices": 2, "trainer.strategy": "ddp", "trainer.accelerator": "cpu"}
    )

    def job(name: str, plan: str, final: str) -> list[list[dict]]:
        out = tmp_path / f"{name}.json"
        proc = subprocess.run(
            [sys.executable, "-m", "tests.helpers.fault_job", str(out), plan, "group", final, *ddp],
            cwd=REPO,
            start_new_session=True,
            capture_output=True,
            text=True,
            timeout=420,
            env={**env, "MASTER_PORT": str(free_port())},
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        return [json.loads(out.with_name(f"{name}.rank{r}.json").read_text()) for r in range(2)]

    cut = job("cut", "SIGUSR2@2", "no")
    for r, starts in enumerate(cut):
        (start,) = starts
        assert (start["rank"], start["world_size"]) == (r, 2)
        assert start["received"] == ["SIGUSR2"]  # every rank got the group signal ...
        assert start["saves"] == 1 and len(start["keys"]) == 2  # ... and all stopped at the same batch
    assert calls.read_text().split("\n") == ["requeue 4242", ""]  # rank 0, once, after the save
    ckpt = torch.load(tmp_path / "ddp" / "checkpoints" / "last.ckpt", weights_only=False)
    assert ckpt["global_step"] == 4

    resumed = job("resumed", "", "yes")  # the requeued job: same command, run.ckpt_path=last
    cfg = load_config(TINY, ddp)
    shards = ShardSet(cfg.data.train_shards)
    clips = shards.clips_of(sequence_ids(cfg.data.train_sequences))
    for r in range(2):
        (start,) = resumed[r]
        ds = TrainClipDataset(
            shards.read_clip,
            clips,
            transform=None,
            batch_size=2,
            sub_clip_len=2,
            seed=cfg.run.seed,
            rank=r,
            world_size=2,
        )
        assert cut[r][0]["keys"] + start["keys"] == ds.batch_keys(0)  # the exact next batch, no clip twice
        assert start["global_step"] == 6 and start["reason"] is None
    assert calls.read_text().count("requeue") == 1


class FakeClock(L.Callback):
    """The handler's clock advances one second per training batch (at its start)."""

    def __init__(self) -> None:
        self.now = 0.0

    def setup(self, trainer, pl_module, stage) -> None:
        next(c for c in trainer.callbacks if isinstance(c, PreemptionHandler)).clock = lambda: self.now

    def on_train_batch_start(self, *args) -> None:
        self.now += 1.0


@pytest.mark.slow
def test_max_time_stops_inside_the_epoch_resumes_exactly_and_is_each_starts_budget(tiny_world, tmp_path, straight):
    """Lightning's Timer stopped at the epoch's end state (the resume skipped the rest of
    the epoch) and its elapsed time carried over into the resumed run."""
    clock = FakeClock()  # shared by the starts: 1 s per batch over the whole run
    starts = []
    for _ in range(3):
        cfg = load_config(
            TINY,
            overrides(tiny_world, tmp_path, "timed", **{"trainer.max_time": "00:00:00:02", "run.ckpt_path": "last"}),
        )
        rec = RecordSteps()
        trainer, _ = fit(cfg, [rec, clock])
        handler = next(c for c in trainer.callbacks if isinstance(c, PreemptionHandler))
        starts.append((rec, handler.reason))
    # each start gets its own 2 s: 2 batches each (a carried-over budget would stop the second
    # start after its first batch); the stop falls inside the epoch and the next start continues
    assert [len(rec.keys) for rec, _ in starts] == [2, 2, 2]
    assert [reason for _, reason in starts[:2]] == ["trainer.max_time"] * 2
    assert [k for rec, _ in starts for k in rec.keys] == straight["keys"]
    assert np.allclose([x for rec, _ in starts for x in rec.losses], straight["losses"], rtol=0, atol=1e-6)


def test_process_clock_budget_counts_this_processs_cpu_time_not_elapsed_time():
    """trainer.max_time_clock=process: time the process waits (other jobs on the cores, here a
    sleep) is not charged; CPU time it spends is. Sized by CPU work, so a busy machine only makes
    the test take longer."""
    budget = 0.3  # CPU seconds
    handlers = {
        name: PreemptionHandler(None, max_time=timedelta(seconds=budget), clock=name) for name in ("wall", "process")
    }
    for h in handlers.values():
        h.on_train_start(None, None)
    time.sleep(budget + 0.1)  # elapsed, not CPU time
    assert handlers["wall"]._out_of_time() and not handlers["process"]._out_of_time()
    start = time.process_time()
    while time.process_time() - start < budget + 0.05:  # burn CPU time
        sum(i * i for i in range(1000))
    assert handlers["process"]._out_of_time()


def test_an_unknown_budget_clock_is_a_config_error():
    with pytest.raises(ConfigError, match="trainer.max_time_clock"):
        load_config(TINY, ["trainer.max_time_clock=cpu"])


WATCHDOG_JOB = """
import signal, sys, time
from dvlo4d.training.callbacks import LastCheckpoint, PreemptionHandler
from dvlo4d.training.watchdog import LoaderWatchdog
ckpt_dir = sys.argv[1]
last = LastCheckpoint(ckpt_dir, every_n_batches=0)
dog = LoaderWatchdog(grace_s=1.0, checkpoint=last.path, poll_s=0.05)
handler = PreemptionHandler(last, watchdog=dog)
signal.signal(signal.SIGTERM, handler.request)
dog.on_train_batch_start(None, None, None, 0)  # computing a batch: the boundary will come
print("computing", flush=True)
signal.raise_signal(signal.SIGTERM)
time.sleep(3.0)  # a batch that computes 3 x the grace is waited for
print("computed", flush=True)
dog.on_train_batch_end(None, None, None, None, 0)  # the next fetch hangs (a stalled shard server)
time.sleep(60)
print("never", flush=True)
"""


@pytest.mark.slow
def test_a_signal_during_a_stuck_fetch_exits_75_within_the_grace_but_a_long_batch_is_waited_for(tmp_path):
    """A SIGTERM while a trickling shard server held the loader had no effect for
    minutes (the flag is read at a batch boundary that never came); under SLURM the SIGKILL then
    found nothing saved. Now the wait for a batch after a signal is bounded by
    trainer.signal_grace_s; computing a batch is not a wait."""
    (tmp_path / "last.ckpt").write_bytes(b"saved before")
    start = time.monotonic()
    res = subprocess.run(
        [sys.executable, "-c", WATCHDOG_JOB, str(tmp_path)], capture_output=True, text=True, timeout=50
    )
    assert res.returncode == 75, (res.stdout, res.stderr)
    assert res.stdout.split() == ["computing", "computed"] and time.monotonic() - start < 50
    assert "signal SIGTERM: the data loader delivered no batch for" in res.stderr
    assert f"a resume starts from {tmp_path / 'last.ckpt'} as last saved" in res.stderr


def test_the_watchdog_survives_pickling_for_spawned_ranks():
    """ddp_spawn pickles the callbacks; a thread lock in the watchdog broke every spawned fit."""
    import pickle

    from dvlo4d.training.watchdog import LoaderWatchdog

    dog = pickle.loads(pickle.dumps(LoaderWatchdog(5.0, "x/last.ckpt")))
    assert dog.grace_s == 5.0 and not dog._stop.is_set() and dog._thread is None
