"""What code and libraries produced a result, stored with it (a study record, say), so that a
figure that cannot be reproduced later can be traced to the code that made it."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # dvlo4d/


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(PACKAGE_DIR), *args], capture_output=True, text=True, timeout=10, check=False
        )
    except (OSError, subprocess.SubprocessError):  # no git on this machine
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def code_provenance() -> dict[str, object]:
    """``version`` of dvlo4d; ``commit`` of the git work tree the package is imported from and
    ``dirty`` (uncommitted changes under the package), both None for an installed wheel; the
    ``torch`` and ``python`` versions."""
    import torch

    from dvlo4d import __version__

    inside = _git("rev-parse", "--is-inside-work-tree") == "true"
    commit = _git("rev-parse", "HEAD") if inside else None
    status = _git("status", "--porcelain", "--", str(PACKAGE_DIR)) if inside else None
    return {
        "version": __version__,
        "commit": commit,
        "dirty": bool(status) if status is not None else None,
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo's ``model name``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Processor", "cpu model") and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def machine() -> dict[str, object]:
    """Where a speed was measured: ``cpu`` (:func:`cpu_model`), ``cores`` (logical CPUs),
    ``torch_threads`` and ``allocator`` (:func:`dvlo4d.runtime.allocator.allocator_setting`)."""
    import torch

    from dvlo4d.runtime.allocator import allocator_setting

    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "allocator": allocator_setting(),
    }
