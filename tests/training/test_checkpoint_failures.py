"""Checkpoint writes that fail (a full disk, injected as ENOSPC in the middle of the
write): a few failed periodic saves are tolerated, more in a row (or one failed final save) stop
the run with exit status 74 naming the file and the OS error, and the message says whether a
previous file is kept."""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

import pytest
import torch

from dvlo4d.cli import main as cli_main
from dvlo4d.errors import EXIT_CHECKPOINT_WRITE
from dvlo4d.training import callbacks as C
from tests.helpers.tiny_runs import TINY, tiny_overrides


class FullDisk:
    """Stands in for :func:`write_checkpoint_file`: writes ``fail`` (a set of 1-based call
    numbers, or None: every call) fail with ENOSPC after a few bytes; the others write."""

    def __init__(self, fail: set[int] | None = None):
        self.fail, self.calls = fail, 0
        self.write = C.write_checkpoint_file

    def __call__(self, checkpoint: dict, f) -> None:
        self.calls += 1
        if self.fail is None or self.calls in self.fail:
            f.write(b"PK\x03\x04 half a checkpoint")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.write(checkpoint, f)


@pytest.fixture
def disk(monkeypatch):
    def install(fail: set[int] | None = None) -> FullDisk:
        fake = FullDisk(fail)
        monkeypatch.setattr(C, "write_checkpoint_file", fake)
        return fake

    return install


def _fit(world, root: Path, **extra) -> int:
    over = tiny_overrides(world, root, **{"run.name": "disk", "trainer.check_val_every_n_epoch": 100, **extra})
    return cli_main(["fit", "--config", str(TINY), *over])


def _no_temporaries(root: Path) -> bool:
    return not list((root / "disk" / "checkpoints").glob(".*.tmp"))


def test_a_failed_write_names_the_error_and_says_whether_a_previous_file_is_kept(tmp_path, disk, caplog):
    io, target = C.AtomicCheckpointIO(), tmp_path / "last.ckpt"
    disk({1, 3})
    with caplog.at_level(logging.ERROR, logger=C.__name__):
        io.save_checkpoint({"w": torch.zeros(2)}, target)
    assert "ENOSPC: No space left on device; there is no previous file" in caplog.text
    assert "previous file is kept" not in caplog.text and not target.exists() and not list(tmp_path.iterdir())
    assert (io.failures_in_a_row, io.failed_saves) == (1, 1)
    io.save_checkpoint({"w": torch.ones(2)}, target)  # the second write goes through
    assert io.failures_in_a_row == 0
    caplog.clear()
    with caplog.at_level(logging.ERROR, logger=C.__name__):
        io.save_checkpoint({"w": torch.full((2,), 2.0)}, target)
    assert "the previous file is kept" in caplog.text and io.last_failure.startswith(f"{target}: ENOSPC")
    assert torch.equal(torch.load(target)["w"], torch.ones(2)) and [p.name for p in tmp_path.iterdir()] == [target.name]


def test_periodic_saves_failing_past_the_limit_stop_the_run_with_exit_74(tiny_world, tmp_path, disk, capsys):
    fake = disk()  # the disk is full from the start
    status = _fit(
        tiny_world, tmp_path, **{"trainer.checkpoint_every_n_steps": 1, "trainer.max_failed_periodic_saves": 3}
    )
    err = capsys.readouterr().err
    assert status == EXIT_CHECKPOINT_WRITE and fake.calls == 3  # stopped at the third failed save in a row
    last = tmp_path / "disk" / "checkpoints" / "last.ckpt"
    assert f"{last}: ENOSPC: No space left on device; there is no previous file" in err
    assert "3 time(s) in a row" in err and not last.exists() and _no_temporaries(tmp_path)


@pytest.mark.slow
def test_a_few_failed_periodic_saves_are_tolerated(tiny_world, tmp_path, disk):
    fake = disk({1, 2})  # two in a row, under the default limit of 3
    assert _fit(tiny_world, tmp_path, **{"trainer.checkpoint_every_n_steps": 1}) == 0
    assert fake.calls > 3 and (tmp_path / "disk" / "checkpoints" / "last.ckpt").is_file()


@pytest.mark.slow
def test_a_failed_final_save_is_an_error_and_the_previous_last_ckpt_is_kept(tiny_world, tmp_path, disk, capsys):
    fake = disk({2})  # the epoch-end save writes, the final one (train end) fails
    status = _fit(tiny_world, tmp_path, **{"trainer.checkpoint_every_n_steps": 0})
    err = capsys.readouterr().err
    last = tmp_path / "disk" / "checkpoints" / "last.ckpt"
    assert status == EXIT_CHECKPOINT_WRITE and fake.calls == 2
    assert f"{last}: ENOSPC: No space left on device; the previous file is kept" in err and "limit 1" in err
    assert last.is_file() and _no_temporaries(tmp_path)
