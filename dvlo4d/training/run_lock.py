"""One writer per run directory: ``<run dir>/.lock``, taken by ``dvlo4d fit`` before it writes there.

The lock is a file created with ``O_CREAT | O_EXCL`` (atomic on local file systems and on NFSv3
and later, unlike ``fcntl``/``flock`` locks, which many shared file systems do not honour or
honour per node only). It holds a JSON record of the holder: host, PID (and the PID's start time,
so a reused PID is not taken for the holder), SLURM job id and restart count, start time and a
random token. A second ``dvlo4d fit`` on the same directory is refused with a
:class:`~dvlo4d.errors.RunLockedError` naming the holder, unless the lock is stale:

* its host is this host and its PID is not running (or is another process now), or
* it names this job's SLURM job id with a lower restart count, from another host: the job was
  requeued, and SLURM starts a requeued job only after the old one ended.

A live holder on this host is never taken over, whatever its restart count. Where it is this
SLURM job's previous run (a requeue that started while the old process still saves its last
checkpoint), the start waits up to :data:`REQUEUE_WAIT_S` for it to end, then is refused (exit 73)
naming the holder.

A stale lock is taken over, with a warning naming the old holder. Two starts that find the same
stale lock at once serialise on a second ``O_EXCL`` file (``.lock.takeover``), so one of them wins.

What is guaranteed: while a holder runs, no second ``dvlo4d fit`` takes the directory (given an
atomic ``O_EXCL`` create, which NFSv2 lacks). What is not: a lock of a process on another host,
under another SLURM job, is never judged stale automatically (its liveness cannot be checked from
here); if that process is gone, delete the file. A ``kill -9`` or a node crash leaves the file
behind; the next start on the same host, or the requeued job, takes it over.

Under DDP only the process that will be global rank 0 takes the lock (:func:`holds_lock`): the
other ranks run the same command line and must not be refused.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType
from typing import Any

from lightning.fabric.plugins.environments import SLURMEnvironment, TorchElasticEnvironment

from dvlo4d.errors import RunLockedError, StorageError

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
TAKEOVER_NAME = ".lock.takeover"
TAKEOVER_STALE_S = 60.0  # a takeover file older than this was left by a start that died mid-takeover
UNREADABLE_GRACE_S = 10.0  # an unreadable lock younger than this is being written by its holder
REQUEUE_WAIT_S = 120.0  # how long a requeued start waits for its job's previous run, alive on this host, to end


def launch_rank() -> int:
    """The global rank this process will get, from the environment before the Trainer exists:
    torchrun's ``RANK``; under srun ``SLURM_PROCID``; else ``NODE_RANK`` / ``LOCAL_RANK``
    (Lightning's DDP children get ``LOCAL_RANK`` >= 1; the launching process has none)."""
    env = os.environ
    if TorchElasticEnvironment.detect():
        return int(env.get("RANK", 0))
    if SLURMEnvironment.detect():
        return int(env.get("SLURM_PROCID", 0))
    node = int(env.get("NODE_RANK", env.get("GROUP_RANK", 0)))
    return node + int(env.get("LOCAL_RANK", 0))  # 0 only for node 0, local rank 0


def holds_lock() -> bool:
    """Whether this process is the one to take the run directory's lock (global rank 0; a
    process with a ``LOCAL_RANK`` other than 0 never is)."""
    return launch_rank() == 0 and int(os.environ.get("LOCAL_RANK", 0)) == 0


def _pid_start(pid: int) -> str | None:
    """The start time of ``pid`` in clock ticks since boot (Linux), None where unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rpartition(")")[2].split()[19]  # field 22, counted after the command name


def _alive(pid: int, start: str | None) -> bool:
    """Whether process ``pid`` runs on this host and is the one that started at ``start``."""
    if pid <= 0:  # os.kill(0 or -1, 0) would ask about process groups
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        pass
    now = _pid_start(pid)
    return start is None or now is None or now == start


def own_record() -> dict[str, Any]:
    """This process's holder record."""
    env = os.environ
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "pid_start": _pid_start(os.getpid()),
        "slurm_job_id": env.get("SLURM_JOB_ID"),
        "slurm_restart_count": int(env.get("SLURM_RESTART_COUNT", 0)),
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "token": uuid.uuid4().hex,
    }


def describe(record: dict[str, Any]) -> str:
    """``pid 123 on node7 (SLURM job 456), since 2025-01-01T00:00:00+00:00``."""
    job = f" (SLURM job {record['slurm_job_id']})" if record.get("slurm_job_id") else ""
    return f"pid {record.get('pid')} on {record.get('host')}{job}, since {record.get('started')}"


def stale_reason(holder: dict[str, Any], me: dict[str, Any]) -> str | None:
    """Why ``holder``'s lock is stale for ``me``, or None if it may be alive (module docstring)."""
    if holder.get("host") == me["host"]:
        return None if _alive(int(holder.get("pid", -1)), holder.get("pid_start")) else "its process is not running"
    if earlier_run_of_this_job(holder, me):
        return "it is this SLURM job's run on another node before its requeue"
    return None


def earlier_run_of_this_job(holder: dict[str, Any], me: dict[str, Any]) -> bool:
    """Whether ``holder`` is this SLURM job before a requeue (the same job id, a lower restart count)."""
    same_job = bool(holder.get("slurm_job_id")) and holder.get("slurm_job_id") == me["slurm_job_id"]
    return same_job and int(holder.get("slurm_restart_count", 0)) < int(me["slurm_restart_count"])


class RunLock:
    """The lock of one run directory (module docstring); a context manager that acquires and
    releases it. ``enabled=False`` (DDP ranks other than 0): does nothing."""

    def __init__(self, run_root: str | os.PathLike, enabled: bool = True):
        self.path = Path(run_root) / LOCK_NAME
        self.enabled = enabled
        self.record: dict[str, Any] | None = None  # ours, while held

    def __enter__(self) -> RunLock:
        if self.enabled:
            self.acquire()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.release()

    def acquire(self, attempts: int = 5, requeue_wait_s: float = REQUEUE_WAIT_S) -> None:
        """Take the lock, or raise :class:`RunLockedError` naming the live holder. A live holder
        that is this SLURM job's previous run is waited for, up to ``requeue_wait_s`` seconds."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(self.path.parent, "create the run directory", exc) from exc
        me = own_record()
        deadline = time.monotonic() + requeue_wait_s
        tries = 0
        while tries < attempts:
            if self._create(me):
                return
            holder = self._read()
            if holder is None:
                time.sleep(0.2)  # being written, or removed, just now
                tries += 1
                continue
            reason = stale_reason(holder, me)
            if reason is None:
                if earlier_run_of_this_job(holder, me) and time.monotonic() < deadline:
                    time.sleep(1.0)  # the requeued job's old process is still saving: not a try
                    continue
                waited = (
                    f" It is this SLURM job's previous run and still ran after {requeue_wait_s:.0f} s."
                    if earlier_run_of_this_job(holder, me)
                    else ""
                )
                raise RunLockedError(
                    f"{self.path.parent} is in use by another dvlo4d fit: {describe(holder)} (lock file {self.path}).{waited} "
                    f"Wait for it to end, or pick another run.name; if that process is gone, delete the lock file"
                )
            if self._take_over(holder, me):
                log.warning("took over the stale lock %s of %s: %s", self.path, describe(holder), reason)
                return
            time.sleep(0.2)
            tries += 1
        guard = self.path.with_name(TAKEOVER_NAME)
        raise RunLockedError(
            f"{self.path}: cannot take the run directory's lock: other starts are contending for it, or a start "
            f"died while taking it over and left {guard} (removed automatically once it is {TAKEOVER_STALE_S:.0f} s "
            f"old; delete it if no other dvlo4d fit is starting here)"
        )

    def release(self) -> None:
        """Remove the lock file if it is still ours."""
        if self.record is None:
            return
        holder = self._read()
        if holder is not None and holder.get("token") == self.record["token"]:
            self.path.unlink(missing_ok=True)
        self.record = None

    def _create(self, me: dict[str, Any]) -> bool:
        """Create the lock holding ``me``; False if it exists. A lock that cannot be written
        whole (no space, a read-only file system) is removed, never left empty."""
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        except OSError as exc:
            raise StorageError(self.path, "create the run directory's lock", exc) from exc
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            self.path.unlink(missing_ok=True)
            raise StorageError(self.path, "write the run directory's lock", exc) from exc
        self.record = me
        return True

    def _read(self) -> dict[str, Any] | None:
        """The holder's record; None if the file is gone or (briefly) unreadable. A lock that stays
        unreadable past :data:`UNREADABLE_GRACE_S` counts as a holder that died while writing it."""
        try:
            text = self.path.read_text()
            age = time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return None
        try:
            record = json.loads(text)
        except json.JSONDecodeError:
            record = None
        if isinstance(record, dict):
            return record
        if age < UNREADABLE_GRACE_S:
            return None
        return {"host": socket.gethostname(), "pid": -1, "started": "(unreadable lock file)", "token": None}

    def _take_over(self, stale: dict[str, Any], me: dict[str, Any]) -> bool:
        """Replace the ``stale`` lock by ours; False if another start got there first."""
        guard = self.path.with_name(TAKEOVER_NAME)
        try:
            fd = os.open(guard, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                if time.time() - guard.stat().st_mtime > TAKEOVER_STALE_S:
                    guard.unlink(missing_ok=True)
            except FileNotFoundError:
                pass
            return False
        try:
            current = self._read()
            if current is not None and current.get("token") != stale.get("token"):
                return False  # the lock changed hands meanwhile
            self.path.unlink(missing_ok=True)
            return self._create(me)
        finally:
            os.close(fd)
            guard.unlink(missing_ok=True)
