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


def test_building_the_parser_imports_neither_torch_nor_lightning():
    """``dvlo4d --help`` (and every parse error) stays fast: heavy imports wait for a handler."""
    code = (
        "import sys; from dvlo4d.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('torch', 'lightning', 'webdataset') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
