"""One writer per run directory: a second ``dvlo4d fit`` on a directory whose lock a
live process holds is refused naming the holder (exit 73, nothing written); a stale lock (dead
PID on this host, the same SLURM job after a requeue, an unreadable leftover) is taken over with
a warning; only global rank 0 takes the lock; the lock is released on success and on error."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dvlo4d.cli import main as cli_main
from dvlo4d.errors import EXIT_ERROR, EXIT_RUN_LOCKED, RunLockedError
from dvlo4d.training import run_lock as RL
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import TINY, tiny_overrides

HOLD = (
    "import sys, time\nfrom dvlo4d.training.run_lock import RunLock\n"
    "RunLock(sys.argv[1]).acquire()\nprint('held', flush=True)\ntime.sleep(120)\n"
)
RANK_ENV = (
    "RANK",
    "LOCAL_RANK",
    "NODE_RANK",
    "GROUP_RANK",
    "LOCAL_WORLD_SIZE",
    "WORLD_SIZE",
    "MASTER_ADDR",
    "MASTER_PORT",
    "TORCHELASTIC_RUN_ID",
    "SLURM_NTASKS",
    "SLURM_PROCID",
    "SLURM_JOB_NAME",
    "SLURM_JOB_ID",
    "SLURM_RESTART_COUNT",
)


@pytest.fixture
def clean_env(monkeypatch):
    for key in RANK_ENV:
        monkeypatch.delenv(key, raising=False)
    return monkeypatch


@pytest.fixture
def holder(tmp_path):
    """A live process on this host that holds ``tmp_path/run``'s lock."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(tmp_path / "run")], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        proc.kill()
        proc.wait(30)


def _fit(world, root: Path, **extra) -> int:
    over = tiny_overrides(
        world,
        root,
        **{"run.name": "run", "trainer.check_val_every_n_epoch": 100, "trainer.limit_train_batches": 2, **extra},
    )
    return cli_main(["fit", "--config", str(TINY), *over])


@pytest.mark.slow
def test_a_fit_is_refused_while_a_live_process_holds_the_run_and_takes_the_lock_once_it_died(
    tiny_world, tmp_path, holder, clean_env, capsys, caplog
):
    assert _fit(tiny_world, tmp_path) == EXIT_RUN_LOCKED
    err = capsys.readouterr().err
    assert f"pid {holder.pid} on {socket.gethostname()}" in err and "in use by another dvlo4d fit" in err
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".lock"]  # nothing else was written
    holder.kill()
    holder.wait(30)
    with caplog.at_level(logging.WARNING, logger=RL.__name__):
        assert _fit(tiny_world, tmp_path) == 0
    assert f"took over the stale lock {tmp_path / 'run' / '.lock'} of pid {holder.pid}" in caplog.text
    assert "its process is not running" in caplog.text
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").is_file() and not (tmp_path / "run" / ".lock").exists()


def test_the_lock_is_released_when_fit_fails(tiny_world, tmp_path, clean_env):
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last.ckpt").write_bytes(b"x")  # a fresh start over a run: refused
    assert _fit(tiny_world, tmp_path) == EXIT_ERROR
    assert not (tmp_path / "run" / ".lock").exists()


def test_the_record_names_the_holder_and_a_second_lock_is_refused(tmp_path, clean_env):
    clean_env.setenv("SLURM_JOB_ID", "4242")
    with RL.RunLock(tmp_path) as lock:
        record = json.loads((tmp_path / ".lock").read_text())
        assert {k: record[k] for k in ("host", "pid", "slurm_job_id")} == {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "slurm_job_id": "4242",
        }
        assert record["started"] and record["token"] == lock.record["token"]
        with pytest.raises(RunLockedError, match=f"pid {os.getpid()} on .* \\(SLURM job 4242\\)"):
            RL.RunLock(tmp_path).acquire(attempts=1)
        with RL.RunLock(tmp_path, enabled=False):  # a DDP rank other than 0 takes no lock
            pass
    assert not (tmp_path / ".lock").exists()


def _record(**kw) -> dict:
    base = {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "pid_start": RL._pid_start(os.getpid()),
        "slurm_job_id": None,
        "slurm_restart_count": 0,
        "started": "then",
        "token": "t",
    }
    return {**base, **kw}


def test_which_locks_are_stale():
    me = _record(slurm_job_id="7", slurm_restart_count=1, token="me")
    assert RL.stale_reason(_record(), me) is None  # a live process here
    assert "not running" in RL.stale_reason(_record(pid=2**22 + 12345), me)
    assert "not running" in RL.stale_reason(_record(pid_start="1"), me)  # the PID now belongs to another process
    # this job's run before the requeue, still alive here: never stale (acquire waits for it)
    assert RL.stale_reason(_record(slurm_job_id="7"), me) is None
    assert "not running" in RL.stale_reason(_record(slurm_job_id="7", pid=2**22 + 12345), me)
    assert "requeue" in RL.stale_reason(_record(host="node-b", slurm_job_id="7"), me)
    # the same job at the same restart count on another node: a live sibling start, refused
    assert RL.stale_reason(_record(host="node-b", slurm_job_id="7", slurm_restart_count=1), me) is None
    assert RL.stale_reason(_record(host="node-b", slurm_job_id="8"), me) is None  # cannot tell: refused
    assert RL.stale_reason(_record(host="node-b"), me) is None


def test_a_stale_or_unreadable_lock_is_taken_over(tmp_path, clean_env, caplog):
    (tmp_path / ".lock").write_text(json.dumps(_record(pid=2**22 + 12345, token="old")))
    with caplog.at_level(logging.WARNING, logger=RL.__name__), RL.RunLock(tmp_path) as lock:
        assert json.loads((tmp_path / ".lock").read_text())["token"] == lock.record["token"] != "old"
    assert "took over the stale lock" in caplog.text
    (tmp_path / ".lock").write_text("{")  # a holder that died while writing it
    old = os.stat(tmp_path / ".lock").st_mtime - 2 * RL.UNREADABLE_GRACE_S
    os.utime(tmp_path / ".lock", (old, old))
    with RL.RunLock(tmp_path) as lock:
        assert lock.record is not None
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "env, holds",
    [
        ({}, True),
        ({"LOCAL_RANK": "1"}, False),  # a Lightning DDP child
        ({"NODE_RANK": "1"}, False),  # node 1 of a MASTER_ADDR/NODE_RANK launch
        ({"SLURM_NTASKS": "2", "SLURM_PROCID": "0", "SLURM_JOB_NAME": "j"}, True),
        ({"SLURM_NTASKS": "2", "SLURM_PROCID": "1", "SLURM_JOB_NAME": "j"}, False),  # an srun task
        (
            {
                "TORCHELASTIC_RUN_ID": "x",
                "RANK": "1",
                "LOCAL_RANK": "0",
                "GROUP_RANK": "1",
                "LOCAL_WORLD_SIZE": "1",
                "WORLD_SIZE": "2",
                "MASTER_ADDR": "h",
                "MASTER_PORT": "1",
            },
            False,
        ),  # torchrun, node 1
    ],
)
def test_only_global_rank_zero_takes_the_lock(clean_env, env, holds):
    for key, value in env.items():
        clean_env.setenv(key, value)
    assert RL.holds_lock() is holds


@pytest.mark.slow
def test_a_requeue_never_takes_over_its_jobs_live_previous_run(tmp_path, clean_env):
    """With SLURM_JOB_ID=777, restart count 0 training, the same command at restart
    count 1 took the lock over and both trained in one directory. Now it waits for the old
    process, then is refused (exit 73) naming it; once that process is gone it takes over."""
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        record = _record(pid=holder.pid, pid_start=RL._pid_start(holder.pid), slurm_job_id="777", token="old")
        (tmp_path / ".lock").write_text(json.dumps(record))
        clean_env.setenv("SLURM_JOB_ID", "777")
        clean_env.setenv("SLURM_RESTART_COUNT", "1")
        start = time.monotonic()
        with pytest.raises(RunLockedError, match=f"pid {holder.pid} .*SLURM job 777.*previous run") as err:
            RL.RunLock(tmp_path).acquire(requeue_wait_s=1.5)
        assert err.value.exit_status == 73 and time.monotonic() - start >= 1.5  # it waited first
        assert json.loads((tmp_path / ".lock").read_text())["token"] == "old"
        lock = RL.RunLock(tmp_path)
        threading.Timer(1.0, lambda: (holder.kill(), holder.wait())).start()  # the old process ends (reaped) meanwhile
        lock.acquire(requeue_wait_s=60)
        assert json.loads((tmp_path / ".lock").read_text())["token"] == lock.record["token"]
        lock.release()
    finally:
        holder.kill()
        holder.wait()


def test_a_left_takeover_guard_is_named(tmp_path, clean_env):
    (tmp_path / ".lock").write_text(json.dumps(_record(pid=2**22 + 12345, token="old")))
    (tmp_path / ".lock.takeover").write_text("")
    with pytest.raises(RunLockedError, match="lock.takeover"):
        RL.RunLock(tmp_path).acquire(attempts=2)


@pytest.mark.parametrize("where", ["mkdir", "open", "fsync"])
def test_a_run_root_that_cannot_be_written_is_one_message_and_leaves_no_empty_lock(
    tiny_world, tmp_path, monkeypatch, capsys, where
):
    """A read-only run root was an OSError traceback (exit 1), and a full disk at
    the lock left a 0-byte .lock. The faults are injected (this suite may run as root, which a
    chmod does not stop)."""
    import errno

    code = {"mkdir": errno.EROFS, "open": errno.EROFS, "fsync": errno.ENOSPC}[where]

    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    real_open = os.open
    if where == "mkdir":
        monkeypatch.setattr(Path, "mkdir", fail)
    elif where == "open":
        monkeypatch.setattr(
            os, "open", lambda p, *a, **k: fail() if str(p).endswith(".lock") else real_open(p, *a, **k)
        )
    else:
        monkeypatch.setattr(os, "fsync", fail)
    args = ["fit", "--config", str(TINY), *tiny_overrides(tiny_world, tmp_path)]
    assert cli_main(args) == EXIT_ERROR
    err = capsys.readouterr().err
    run = tmp_path / "tiny"
    want = {
        "mkdir": f"{run}: cannot create the run directory: the file system is read-only (EROFS)",
        "open": f"{run / '.lock'}: cannot create the run directory's lock: the file system is read-only (EROFS)",
        "fsync": f"{run / '.lock'}: cannot write the run directory's lock: no space is left on the device (ENOSPC)",
    }[where]
    assert want in err and "Traceback" not in err, err
    assert not list(tmp_path.rglob(".lock"))
