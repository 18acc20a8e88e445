"""dvlo4d.runtime.provenance: the code that made a result, checked against git run here."""

from __future__ import annotations

import subprocess

import torch

import dvlo4d
from dvlo4d.runtime import provenance


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(provenance.PACKAGE_DIR), *args], capture_output=True, text=True)


def test_provenance_names_the_checkout_commit_and_whether_it_is_dirty():
    got = provenance.code_provenance()
    assert got["version"] == dvlo4d.__version__ and got["torch"] == torch.__version__
    head = _git("rev-parse", "HEAD")
    if head.returncode != 0:  # an installed wheel: no work tree to name
        assert got["commit"] is None and got["dirty"] is None
        return
    assert got["commit"] == head.stdout.strip()
    status = _git("status", "--porcelain", "--", str(provenance.PACKAGE_DIR)).stdout.strip()
    assert got["dirty"] is bool(status)


def test_provenance_without_git_says_so(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")  # no git executable
    got = provenance.code_provenance()
    assert got["commit"] is None and got["dirty"] is None and got["version"] == dvlo4d.__version__


def test_machine_names_the_cpu_and_the_thread_counts():
    from dvlo4d.runtime.provenance import machine

    m = machine()
    assert isinstance(m["cpu"], str) and m["cpu"] and m["cores"] >= 1 and m["torch_threads"] >= 1
    assert m["allocator"]["retain_freed_memory"] in (True, False)  # where the speed's allocator is said
