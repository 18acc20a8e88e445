"""A stranger's first hour (issue 33, items 3 and 5): every error met on the README's path names
the fix, before any framework banner, and ``dvlo4d evaluate`` shows the reference rows by default."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dvlo4d import cli
from dvlo4d.config import load_config
from dvlo4d.training.train import fit, run_dir
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"


def test_fit_without_arguments_gives_examples(capsys):
    assert cli.main(["fit"]) == 2
    err = capsys.readouterr().err
    assert "no --config" in err and "dvlo4d fit --config tiny" in err and "dvlo4d config --list" in err
    assert "dvlo4d synth --out data/synth" in err and "--kind sequences" in err


def test_fit_in_a_fresh_clone_says_how_to_write_the_shards_before_lightning_speaks(tmp_path):
    """``dvlo4d fit --config conf/experiment/tiny.yaml`` where no shards were written: the
    message gives the shards and synth commands, and Lightning has printed nothing yet."""
    env = {**os.environ, "PATH": str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")}
    proc = subprocess.run(
        ["dvlo4d", "fit", "--config", "conf/experiment/tiny.yaml"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out
    assert "shards/synth_tiny_train: no shard set here" in out
    assert "dvlo4d shards --kitti-root DATA --sequences 00-03 --out shards/synth_tiny_train --clip-len 8" in out
    assert "dvlo4d synth --out data/synth --preset tiny --sequences 00-03,08-09" in out
    for banner in ("GPU available", "TPU available", "Seed set", "LOCAL_RANK"):
        assert banner not in out, banner
    assert not (tmp_path / "runs").exists()  # nothing written


def test_missing_validation_shards_name_the_sequences_command(tiny_world, tmp_path, capsys):
    over = tiny_overrides(tiny_world, tmp_path, **{"data.val_shards": tmp_path / "nowhere"})
    assert cli.main(["fit", "--config", str(TINY), *over]) == 2
    err = capsys.readouterr().err
    assert f"--sequences 08 --out {tmp_path / 'nowhere'} --clip-len 4 --kind sequences" in err


def test_evaluating_clip_shards_says_to_write_sequences(tiny_world, tmp_path, capsys):
    from dvlo4d.data.shards import WriteConfig, write_shards

    clips = tmp_path / "clips"  # 25 frames in clips of 5 pairs: frames 21-24 are in no clip
    write_shards(
        WriteConfig(root=str(tiny_world["kitti"]), sequences=["00"], out=str(clips), clip_len=5), progress=False
    )
    # the shard check comes before the checkpoint is even opened
    rc = cli.main(
        [
            "evaluate",
            "--ckpt",
            str(tmp_path / "any.ckpt"),
            "--shards",
            str(clips),
            "--sequences",
            "00",
            "--out",
            str(tmp_path / "ev"),
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2
    assert "these are clip shards" in err and "--kind sequences" in err and "chunks end at frame" not in err


def test_a_missing_shard_folder_says_how_to_write_one(tmp_path, capsys):
    rc = cli.main(
        [
            "evaluate",
            "--ckpt",
            str(tmp_path / "any.ckpt"),
            "--shards",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "ev"),
        ]
    )
    assert rc == 2 and "manifest not found: no shard set in" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_prints_zero_motion_and_mean_velocity_without_flags(tiny_world, tmp_path, capsys):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = load_config(
            TINY,
            tiny_overrides(
                tiny_world,
                tmp_path / "runs",
                **{"run.name": "ev", "trainer.limit_train_batches": 1, "trainer.limit_val_batches": 0},
            ),
        )
        fit(cfg)
        capsys.readouterr()
        ckpt = run_dir(cfg) / "checkpoints" / "last.ckpt"
        assert (
            cli.main(
                [
                    "evaluate",
                    "--ckpt",
                    str(ckpt),
                    "--shards",
                    str(tiny_world["val"]),
                    "--out",
                    str(tmp_path / "ev"),
                    "--no-progress",
                ]
            )
            == 0
        )
        table = capsys.readouterr().out
        rows = [ln.split("|")[1].strip() for ln in table.splitlines() if ln.startswith("| ")]
        assert {"DVLO4D", "Zero motion", "Mean velocity"} <= set(rows), table
        assert "KISS-ICP" not in rows  # only with --baselines kiss-icp / all
        assert (
            cli.main(
                [
                    "evaluate",
                    "--ckpt",
                    str(ckpt),
                    "--shards",
                    str(tiny_world["val"]),
                    "--out",
                    str(tmp_path / "ev0"),
                    "--no-progress",
                    "--baselines",
                    "none",
                ]
            )
            == 0
        )
        rows = [ln.split("|")[1].strip() for ln in capsys.readouterr().out.splitlines() if ln.startswith("| ")]
        assert "Zero motion" not in rows and "DVLO4D" in rows
    finally:
        torch.set_num_threads(before)
