"""Files written whole or not at all.

:func:`atomic_write` writes into a temporary file beside the target (same folder, so the rename
stays on one file system), flushes and ``fsync``s it, gives it the permissions a plain ``open``
would (``mkstemp`` creates 0600, which others of a cluster group could not read) and renames it
over the target with ``os.replace``. A reader sees the old file or the new one, never half of
one; a write that fails (a full disk, a killed process) leaves the old file as it was and no
temporary file behind. Every file the package writes for others to read back (configs, shard
tars and manifests, checkpoints, study results) goes through here.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def current_umask() -> int:
    """The process's umask (reading it means setting it: set it straight back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """``with atomic_write(path) as f: ...``: ``f`` is a temporary file that replaces ``path``
    when the block ends without an exception (``mode``: ``"wb"`` or ``"w"``)."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write: mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):  # the folder itself may be gone or read-only
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(path)  # a failed write or fsync names no file: name the target
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """``path`` holds ``text`` (atomically)."""
    with atomic_write(path, "w") as f:
        f.write(text)


def json_ready(obj: Any) -> Any:
    """``obj`` (plain containers) with NaN and +-Inf replaced by None: strict JSON has neither."""
    return json.loads(json.dumps(obj), parse_constant=lambda _: None)


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> None:
    """``path`` holds ``obj`` as strict JSON (atomically; NaN refused, see :func:`json_ready`)."""
    write_text(path, json.dumps(obj, indent=indent, allow_nan=False))
