"""``dvlo4d`` commands run by :mod:`dvlo4d.benchmarks.gpu_figures` in child processes of this
Python (a clean memory peak per measurement; one that fails or runs out of time is reported, not
raised), and the JSON a ``dvlo4d bench`` child printed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any

CLI = "import sys; from dvlo4d.cli import main; sys.exit(main())"  # python -c CLI ARGS: the dvlo4d command


def dvlo4d(args: list[str], timeout: float, env: dict | None = None) -> tuple[int, str, str]:
    """Run ``dvlo4d ARGS`` with this Python: (status, stdout, stderr tail)."""
    try:
        proc = subprocess.run(
            [sys.executable, "-c", CLI, *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env={**os.environ, **(env or {})},
        )
    except subprocess.TimeoutExpired as exc:
        return (
            124,
            (exc.stdout or b"").decode() if isinstance(exc.stdout, bytes) else (exc.stdout or ""),
            f"timed out after {timeout:g} s",
        )
    return proc.returncode, proc.stdout, proc.stderr[-3000:]


def json_of(stdout: str) -> Any:
    """The JSON object a ``dvlo4d bench`` printed (the last top-level ``{`` ... ``}``)."""
    start = stdout.find("\n{") + 1 if not stdout.startswith("{") else 0
    return json.loads(stdout[start:])
