"""The C allocator's handling of freed memory: keep it in the process instead of handing it back.

A CPU forward pass allocates and frees tensors of a few MB each op after op (the paper-size
cost volume: (18594, 128) float32 activations, 9.5 MB). glibc's ``malloc`` serves blocks above
its mmap threshold (128 KiB at start, raised on the fly up to 32 MiB) with fresh ``mmap`` pages
and trims the top of its heap once 128 KiB of it is free, so the next block of the same size
costs its pages' first-touch faults again: ~35,000 minor page faults per online paper-size pair
on this project's CPU machine, a third of the online step's time in the kernel zeroing pages.

:func:`retain_freed_memory` raises both thresholds with ``mallopt(3)`` once, at the start of a
``dvlo4d`` command, so freed blocks below ``mmap_threshold`` are reused from the heap and up to
``trim_threshold`` of free heap stays mapped. Nothing computed changes; the process keeps up to
``trim_threshold`` more resident memory after its peak than it would otherwise. This is what
PyTorch's CPU performance tuning guide gets from swapping in jemalloc or TCMalloc, without a
library to install. Other platforms (macOS, musl) keep their allocator; ``DVLO4D_RETAIN_FREED_MEMORY=0``
in the environment keeps glibc's defaults too. ``dvlo4d bench`` records which applied
(:func:`allocator_setting`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

MMAP_THRESHOLD = 32 * 1024 * 1024  # bytes: glibc's own ceiling for its dynamic threshold
TRIM_THRESHOLD = 256 * 1024 * 1024  # bytes of free heap kept mapped
ENV = "DVLO4D_RETAIN_FREED_MEMORY"

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc <malloc.h>
_applied: dict[str, int] | None = None


def _glibc() -> ctypes.CDLL | None:
    """The process's C library when it is glibc (the one with ``mallopt`` and its thresholds)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018 - present in glibc only
        return libc
    except (OSError, AttributeError):
        return None


def retain_freed_memory(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Raise glibc's mmap and trim thresholds for this process (and the workers it forks).

    Returns True when both were set; False on another C library, when ``mallopt`` refused a
    value, or when ``DVLO4D_RETAIN_FREED_MEMORY=0``. Idempotent."""
    global _applied
    if os.environ.get(ENV, "1").strip() in ("0", "false", "no", "off"):
        return False
    libc = _glibc()
    if libc is None:
        return False
    ok = libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok = libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1 and ok
    if ok:
        _applied = {"mmap_threshold": int(mmap_threshold), "trim_threshold": int(trim_threshold)}
    return ok


def allocator_setting() -> dict[str, object]:
    """What :func:`retain_freed_memory` set in this process: ``{"retain_freed_memory": False}``
    or the thresholds it set (bytes)."""
    return {"retain_freed_memory": _applied is not None, **(_applied or {})}
