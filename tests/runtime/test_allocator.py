"""dvlo4d.runtime.allocator: freed tensors are reused from the heap, not page-faulted in again.

Measured in fresh interpreters by what glibc reports (``mallinfo2``: bytes served by mmap) and
the page faults counted (``ru_minflt``): fixed work, nothing that depends on the machine's speed."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from dvlo4d.runtime import allocator

_PROBE = """
import ctypes, json, resource, sys
import torch
from dvlo4d.runtime.allocator import allocator_setting, retain_freed_memory
torch.set_num_threads(1)
applied = retain_freed_memory() if sys.argv[1] == "retain" else False

class MallInfo2(ctypes.Structure):  # glibc >= 2.33
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
before = libc.mallinfo2().hblkhd
x = torch.empty(5_000_000)  # 20 MB: above glibc's starting mmap threshold, below the raised one
mapped = libc.mallinfo2().hblkhd - before  # bytes of it served by mmap
del x

def step():  # a forward pass's pattern: a chain of 9.6 MB activations, each made while its input lives
    x = torch.ones(2_400_000)
    for _ in range(8):
        x = x + 1

for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"applied": applied, "mapped": mapped, "faults": faults, "setting": allocator_setting()}))
"""


def _probe(mode: str, env: dict[str, str] | None = None) -> dict:
    import os

    done = subprocess.run(
        [sys.executable, "-c", _PROBE, mode],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **(env or {})},
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def _has_mallinfo2() -> bool:
    libc = allocator._glibc()
    return libc is not None and hasattr(libc, "mallinfo2")


needs_glibc = pytest.mark.skipif(not _has_mallinfo2(), reason="glibc >= 2.33 (mallopt, mallinfo2)")


@needs_glibc
def test_retained_memory_serves_tensors_from_the_heap_without_page_faults():
    """glibc's defaults serve a 20 MB tensor by mmap (pages handed back on free, faulted in again
    on the next one: how much of that happens depends on the allocation history); with the
    setting it comes from the heap, and a chain of 9.6 MB activations runs without a fault."""
    plain, kept = _probe("default"), _probe("retain")
    assert plain["mapped"] >= 20_000_000, plain
    assert kept["applied"] and kept["mapped"] == 0, kept
    assert kept["faults"] < 10 * 2_400_000 * 4 // 4096 // 100, kept  # < 1 % of one activation per step
    assert kept["setting"] == {
        "retain_freed_memory": True,
        "mmap_threshold": allocator.MMAP_THRESHOLD,
        "trim_threshold": allocator.TRIM_THRESHOLD,
    }
    assert plain["setting"] == {"retain_freed_memory": False}


@needs_glibc
def test_the_environment_variable_keeps_glibcs_defaults():
    off = _probe("retain", {allocator.ENV: "0"})
    assert off["applied"] is False and off["setting"] == {"retain_freed_memory": False}
    assert off["mapped"] >= 20_000_000


def test_another_c_library_is_left_alone(monkeypatch):
    monkeypatch.setattr(allocator.sys, "platform", "darwin")
    monkeypatch.setattr(allocator, "_applied", None)
    assert allocator._glibc() is None
    assert allocator.retain_freed_memory() is False
    assert allocator.allocator_setting() == {"retain_freed_memory": False}


def test_every_dvlo4d_command_starts_with_the_setting(monkeypatch, capsys):
    from dvlo4d import cli

    calls = []
    monkeypatch.setattr(cli, "retain_freed_memory", lambda: calls.append(True) or True)
    assert cli.main(["config", "--list"]) == 0
    assert calls == [True]
    assert "kitti_paper" in capsys.readouterr().out
