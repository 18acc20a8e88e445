"""Faults of a second campaign, each replayed: a path of the wrong kind, bad environment values,
two shard writers on one folder, a checkpoint write past a file-size limit, a loader worker
killed outright, and flags out of range. Each ends in one message and a documented status."""

from __future__ import annotations

import errno
import json
import logging
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys

import lightning as L
import pytest
import torch

from dvlo4d.cli import main as cli_main
from dvlo4d.config import load_config
from dvlo4d.data.shards import ShardSet
from dvlo4d.data.shards.writer import WRITER_LOCK, writer_lock
from dvlo4d.errors import EXIT_REQUEUE, EXIT_RUN_LOCKED, ConfigError, DataFormatError, LoaderWorkerDiedError
from dvlo4d.training.train import _strategy, fit, run_dir
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import TINY, tiny_overrides


def test_an_output_path_that_is_a_file_is_one_message_and_exit_2(tiny_world, tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    status = cli_main(
        ["shards", "--kitti-root", str(tiny_world["kitti"]), "--sequences", "08", "--out", str(blocker)]
        + ["--kind", "sequences", "--no-progress"]
    )
    assert status == 2
    assert (
        f"{blocker}: cannot create: a file is in the way (a folder is needed there) (EEXIST)" in capsys.readouterr().err
    )
    # evaluate finds it before loading anything (the checkpoint named here does not even exist)
    for out, what in ((blocker, "it is a file"), (blocker / "ev", "a part of its path is a file")):
        status = cli_main(
            ["evaluate", "--ckpt", str(tmp_path / "none.ckpt"), "--shards", str(tiny_world["val"])]
            + ["--out", str(out)]
        )
        assert status == 2 and f"--out {out}: {what}, not a folder" in capsys.readouterr().err


def test_a_run_folder_whose_configs_is_a_file_is_one_message_and_exit_2(tiny_world, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "configs").write_text("x")  # in the way of configs/start-000.yaml
    status = cli_main(["fit", "--config", str(TINY), *tiny_overrides(tiny_world, tmp_path, **{"run.name": "run"})])
    assert status == 2
    assert f"{run / 'configs'}: cannot create: a file is in the way" in capsys.readouterr().err


@pytest.mark.parametrize(
    "name, value, message",
    [
        ("DVLO4D_DDP_TIMEOUT_S", "abc", "DVLO4D_DDP_TIMEOUT_S='abc': must be an integer >= 1 (seconds"),
        ("DVLO4D_DDP_TIMEOUT_S", "-5", "DVLO4D_DDP_TIMEOUT_S='-5': must be an integer >= 1"),
        ("MASTER_PORT", "abc", "MASTER_PORT='abc': must be an integer 1-65535 (the rendezvous port"),
        ("MASTER_PORT", "70000", "MASTER_PORT='70000'"),
    ],
)
def test_bad_environment_values_of_a_ddp_run_name_the_variable(tiny_world, tmp_path, monkeypatch, name, value, message):
    monkeypatch.setenv(name, value)
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **{"trainer.strategy": "ddp"}))
    with pytest.raises(ConfigError, match=f"environment variable {message}".replace("(", r"\(")):
        _strategy(cfg)


def test_a_second_shards_writer_on_a_folder_is_refused_and_leaves_the_first_ones_files(tiny_world, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    in_flight = out / ".out-000000.tar.abcd1234.tmp"  # a shard the first writer is writing
    with writer_lock(out):
        in_flight.write_bytes(b"half a shard")
        status = cli_main(
            ["shards", "--kitti-root", str(tiny_world["kitti"]), "--sequences", "00", "--out", str(out)]
            + ["--clip-len", "4", "--no-progress"]
        )
        err = capsys.readouterr().err
        assert status == EXIT_RUN_LOCKED and in_flight.is_file()
        assert f"{out}: another dvlo4d shards (pid {os.getpid()} on " in err and "choose another --out" in err
    # the lock goes with its holder: now the folder is written (the stale temporary is cleaned)
    assert (
        cli_main(
            ["shards", "--kitti-root", str(tiny_world["kitti"]), "--sequences", "00", "--out", str(out)]
            + ["--clip-len", "4", "--no-progress"]
        )
        == 0
    )
    assert not in_flight.exists() and (out / "manifest.json").is_file() and (out / WRITER_LOCK).is_file()


FILE_SIZE_LIMIT = """
import resource, sys, torch
from pathlib import Path
from dvlo4d.training.callbacks import AtomicCheckpointIO
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))  # `ulimit -f`
io = AtomicCheckpointIO()
target = Path(sys.argv[1])
io.save_checkpoint({"w": torch.zeros(1_000_000)}, target)  # 4 MB
print(io.failures_in_a_row, io.last_failure, sorted(p.name for p in target.parent.iterdir()))
"""


@pytest.mark.slow
def test_a_checkpoint_write_past_the_file_size_limit_is_a_counted_failure_not_a_traceback(tmp_path):
    """torch.save's zip writer turns the EFBIG OSError into 'RuntimeError: ... unexpected pos'."""
    res = subprocess.run(
        [sys.executable, "-c", FILE_SIZE_LIMIT, str(tmp_path / "last.ckpt")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.startswith(f"1 {tmp_path / 'last.ckpt'}: EFBIG: File too large; there is no previous file []")


class KillTheWorker(L.Callback):
    """SIGKILL the loader worker as the third training batch starts, as the out-of-memory killer
    would. torch's SIGCHLD handler may raise at once, inside this hook: at a batch start every
    callback has seen the two finished batches."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx: int) -> None:
        if batch_idx == 2:
            for child in multiprocessing.active_children():
                os.kill(child.pid, signal.SIGKILL)


@pytest.mark.slow
def test_a_killed_loader_worker_saves_last_ckpt_and_exits_for_a_requeue(tiny_world, tmp_path):
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **{"data.num_workers": 1, "run.name": "oom"}))
    with pytest.raises(LoaderWorkerDiedError, match=r"DataLoader worker \(pid") as err:
        fit(cfg, [KillTheWorker()])
    last = run_dir(cfg) / "checkpoints" / "last.ckpt"
    assert err.value.exit_status == EXIT_REQUEUE
    assert f"{last} is saved at step" in str(err.value) and "fewer data.num_workers" in str(err.value)
    saved = torch.load(last, weights_only=False)
    assert saved["global_step"] >= 2 * 2  # at least the two finished batches (2 optimizer steps each)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["synth", "--out", "x", "--frames", "0"], "argument --frames: must be >= 2, got 0"),
        (
            ["evaluate", "--ckpt", "c", "--shards", "s", "--out", "o", "--threads", "-2"],
            "argument --threads: must be >= 0",
        ),
    ],
)
def test_flags_out_of_range_are_refused_by_the_parser(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli_main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_a_shard_that_is_a_folder_and_a_negative_clip_offset_are_named(tiny_world, tmp_path):
    shards = shutil.copytree(tiny_world["val"], tmp_path / "val")
    manifest = json.loads((shards / "manifest.json").read_text())
    manifest["clips"][0]["offset"] = -5  # a byte range a remote read would take at face value
    (shards / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataFormatError, match=r"clips\[0\]\.offset: must be >= 0"):
        ShardSet(shards)
    manifest["clips"][0]["offset"] = 0
    (shards / "manifest.json").write_text(json.dumps(manifest))
    first = shards / manifest["shards"][0]["name"]
    first.unlink()
    first.mkdir()
    with pytest.raises(DataFormatError, match="shard listed in the manifest is a folder"):
        ShardSet(shards)


@pytest.mark.slow
def test_a_full_disk_under_the_csv_logs_is_a_warning_and_training_goes_on(tiny_world, tmp_path, monkeypatch, caplog):
    """It ended a finished, checkpointed fit with exit 2 naming '(a file)'."""
    from lightning.fabric.loggers.csv_logs import _ExperimentWriter

    def full(self) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_ExperimentWriter, "save", full)
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **{"trainer.loggers": "[csv]", "run.name": "full"}))
    with caplog.at_level(logging.WARNING):
        trainer, _ = fit(cfg)
    assert trainer.global_step > 0 and (run_dir(cfg) / "checkpoints" / "last.ckpt").is_file()
    assert caplog.text.count("metrics not written to ") == 1 and "ENOSPC: No space left on device" in caplog.text
