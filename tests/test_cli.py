"""The command line: help lists the sub-commands; errors are clean."""
from __future__ import annotations

import subprocess
import sys


def test_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "dvlo4d.cli", "--help"], capture_output=True, text=True, check=True)
    assert "usage: dvlo4d" in out.stdout
    assert "bench" in out.stdout


def test_console_script_installed():
    from pathlib import Path
    exe = Path(sys.executable).parent / "dvlo4d"
    assert exe.is_file(), "the dvlo4d console script is not installed beside the interpreter"
    out = subprocess.run([exe, "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("dvlo4d ")
