"""The package's exception types and the exit statuses of ``dvlo4d`` commands.

Every data error names the file and what is wrong with it. Each error class carries the exit
status the command line returns for it (``exit_status``), so that a batch script can tell a
job to requeue from a job whose data, config or storage needs a person (docs/FAULT_TOLERANCE.md):

* :data:`EXIT_OK` 0: done, or stopped by a signal / ``trainer.max_time`` with ``last.ckpt`` saved;
* :data:`EXIT_ERROR` 2: the config or the data is wrong: fix it, then resubmit (never requeued);
* :data:`EXIT_RUN_LOCKED` 73: another ``dvlo4d fit`` holds the run directory;
* :data:`EXIT_CHECKPOINT_WRITE` 74: a checkpoint could not be written (full disk, I/O error);
* :data:`EXIT_REQUEUE` 75: a transient failure (the shard server was unreachable for
  ``data.remote_retry_window_s``); ``last.ckpt`` is saved, requeue the job as it is.

73-75 are sysexits.h's EX_CANTCREAT, EX_IOERR and EX_TEMPFAIL.
"""

from __future__ import annotations

import errno
import os

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_RUN_LOCKED = 73
EXIT_CHECKPOINT_WRITE = 74
EXIT_REQUEUE = 75


class DVLO4DError(Exception):
    """Base class of every error dvlo4d raises on purpose."""

    exit_status = EXIT_ERROR


class DataFormatError(DVLO4DError, ValueError):
    """A file on disk is missing, unreadable or malformed.

    ``path`` is the offending file (or folder); the message always starts with it.
    """

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class RemoteUnavailableError(DataFormatError):
    """A remote shard server could not be reached for ``data.remote_retry_window_s``: a network
    failure, not a damaged file (it is counted apart from corrupt clips, and a training run that
    meets it saves ``last.ckpt`` and exits :data:`EXIT_REQUEUE`).

    ``problem`` may be left out so that the error survives a DataLoader worker, which re-raises
    an exception from its message alone."""

    exit_status = EXIT_REQUEUE

    def __init__(self, path: str | os.PathLike, problem: str = ""):
        self.path, self.problem = os.fspath(path), problem
        DVLO4DError.__init__(self, f"{self.path}: {problem}" if problem else self.path)


class ConfigError(DVLO4DError, ValueError):
    """A configuration key is unknown or has a value of the wrong type."""


class TrainingError(DVLO4DError, RuntimeError):
    """A training run cannot give a meaningful result (e.g. it made no optimizer step)."""


class LoaderWorkerDiedError(TrainingError):
    """A data-loader worker process was killed (most often by the kernel's out-of-memory killer):
    ``last.ckpt`` is saved at the batch training stopped at, and the run exits
    :data:`EXIT_REQUEUE` so that a batch script can resume it (with fewer ``data.num_workers``)."""

    exit_status = EXIT_REQUEUE


class CheckpointWriteError(TrainingError):
    """Checkpoints could not be written (``trainer.max_failed_*_saves`` consecutive failures);
    the message names the file and the OS error (ENOSPC, EIO, ...)."""

    exit_status = EXIT_CHECKPOINT_WRITE


class RunLockedError(DVLO4DError):
    """The run directory is held by another ``dvlo4d fit`` (its lock file names the holder)."""

    exit_status = EXIT_RUN_LOCKED


_CAUSES = {
    errno.EROFS: "the file system is read-only",
    errno.ENOSPC: "no space is left on the device",
    errno.EDQUOT: "the disk quota is exceeded",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
}


# a path whose kind is wrong: a file where a folder must be made, a folder where a file is read
_PATH_CONFLICTS = {
    errno.EEXIST: "a file is in the way (a folder is needed there)",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "it is a folder, not a file",
}


class StorageError(DVLO4DError):
    """A path could not be written (a read-only file system, a full disk, no permission); the
    message names the path, what was being done and the cause in words."""

    def __init__(self, path: str | os.PathLike, doing: str, exc: OSError):
        self.path = os.fspath(path)
        self.cause = {**_CAUSES, **_PATH_CONFLICTS}.get(exc.errno or -1, exc.strerror or str(exc))
        super().__init__(
            f"{self.path}: cannot {doing}: {self.cause} ({errno.errorcode.get(exc.errno or -1, 'OSError')})"
        )


def is_path_conflict(exc: OSError) -> bool:
    """Whether ``exc`` is a path of the wrong kind (a file where a folder must be, or the reverse)."""
    return exc.errno in _PATH_CONFLICTS


def is_storage_error(exc: OSError) -> bool:
    """Whether ``exc`` is the storage refusing a write (read-only, full, over quota, no permission)."""
    return exc.errno in _CAUSES
