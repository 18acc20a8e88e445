"""Faults (the others: DDP validation in tests/training/test_ddp_validation.py, signals in
tests/training/test_signals.py): shard integrity, content checks, unlabeled training data, resume that
refuses a changed run, damaged checkpoints, checkpoint permissions, config values, evaluate's
errors."""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
import tarfile
import zlib
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from dvlo4d.cli import main as cli_main
from dvlo4d.config import load_config
from dvlo4d.data import kitti as K
from dvlo4d.data import shards as S
from dvlo4d.data.clip_batch import TENSOR_FIELDS
from dvlo4d.data.datamodule import ClipDataModule
from dvlo4d.errors import ConfigError, DataFormatError, TrainingError
from dvlo4d.training.callbacks import AtomicCheckpointIO
from dvlo4d.training.resume import resolve_ckpt_path
from dvlo4d.training.train import fit, run_dir
from tests.helpers.shard_bytes import clip_member, copy_folder, flip_byte, tar_members
from tests.helpers.tiny_runs import TINY, tiny_overrides

NO_VAL = {"trainer.check_val_every_n_epoch": 100, "trainer.checkpoint_every_n_steps": 0}


def _read_only(raw, epoch=0, augment=False, stream=None, reverse=False) -> dict:
    """A stand-in transform: the clip was read and checked; skip the projection (speed)."""
    return {**{k: torch.zeros(1) for k in TENSOR_FIELDS}, "key": raw.key, "sequence": raw.sequence}


def _datamodule(world, tmp_path, **extra) -> ClipDataModule:
    cfg = load_config(TINY, tiny_overrides(world, tmp_path, **extra))
    dm = ClipDataModule(cfg.data, seed=cfg.run.seed, rank=0, world_size=1)
    dm.setup("fit")
    dm.transform = _read_only
    return dm


def _epochs(dm: ClipDataModule, n: int) -> int:
    """Iterate ``n`` training epochs; returns the summed per-batch skip counts (reads that failed)."""
    failed = 0
    for epoch in range(n):
        dm.set_epoch(epoch)
        failed += sum(b.read.corrupt_skipped for b in dm.train_dataloader())
    return failed


# ----------------------------------------------------------------------------- 3: shard integrity


def test_a_tar_rewritten_without_one_member_is_refused_at_setup_by_name(tiny_world, tmp_path):
    """The reported case: one member dropped, every later offset shifts; used to train on."""
    train = copy_folder(tiny_world["train"], tmp_path / "train")
    shard = sorted(train.glob("*.tar"))[0]
    members = tar_members(shard)
    dropped = next(n for n in members if n.endswith(".003.png"))
    with tarfile.open(shard, "w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in members.items():
            if name != dropped:
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    with pytest.raises(DataFormatError, match="the manifest says") as exc:
        S.ShardSet(train)
    assert str(shard) in str(exc.value)


def test_an_empty_shard_and_a_wrong_manifest_size_are_refused_by_name(tiny_world, tmp_path):
    train = copy_folder(tiny_world["train"], tmp_path / "train")
    shard = sorted(train.glob("*.tar"))[0]
    manifest = json.loads((train / S.MANIFEST).read_text())
    manifest["shards"][0]["bytes"] = 123  # the "a manifest saying 123 for a 73 MB tar"
    (train / S.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DataFormatError, match=r"bytes, the manifest says 123") as exc:
        S.ShardSet(train)
    assert str(shard) in str(exc.value)
    shard.write_bytes(b"")
    with pytest.raises(DataFormatError, match=r"empty shard \(0 bytes\)") as exc:
        S.ShardSet(train)
    assert str(shard) in str(exc.value)


def test_the_manifest_holds_each_members_crc32(tiny_world):
    shards = S.ShardSet(tiny_world["train"])
    assert shards.manifest["format_version"] == S.FORMAT_VERSION == 3
    for path in shards.shard_paths():
        data = tar_members(path)  # read independently, through tarfile
        for c in (c for c in shards.clips if c.shard == path.name):
            assert c.crc32 is not None and len(c.crc32) == len(c.members)
            assert [zlib.crc32(data[f"{c.key}.{s}"]) for s, _, _ in c.members] == list(c.crc32)


def test_a_flipped_byte_fails_its_crc_and_is_skipped_and_counted_once_per_clip(tiny_world, tmp_path):
    train = copy_folder(tiny_world["train"], tmp_path / "train")
    shards = S.ShardSet(train)
    key = shards.clips[3].key
    path, offset, size = clip_member(shards, key, "002.png")
    flip_byte(path, offset + size // 2, 0x01)  # one bit in the middle of an image
    with pytest.raises(DataFormatError, match="CRC-32") as exc:
        S.ShardSet(train).read_clip(shards.clips[3])
    assert f"{path}:{key}.002.png" in str(exc.value)
    # 1 of 12 clips corrupt is under a 10 % limit: skipped, counted once over two epochs
    dm = _datamodule(tiny_world, tmp_path, **{"data.train_shards": train, "data.max_corrupt_fraction": 0.1})
    failed = _epochs(dm, 2)
    assert failed == 2  # read (and skipped) once per epoch ...
    assert dm.corrupt_samples == 1 and dm.corrupt["train"] == {key}  # ... one distinct clip


def test_past_max_corrupt_fraction_the_run_stops_naming_the_shard(tiny_world, tmp_path):
    train = copy_folder(tiny_world["train"], tmp_path / "train")
    shards = S.ShardSet(train)
    for clip in shards.clips[:2]:  # 2 of 12 = 17 % > 10 %
        path, offset, size = clip_member(shards, clip.key, "001.bin")
        flip_byte(path, offset + 5, 0x01)
    dm = _datamodule(tiny_world, tmp_path, **{"data.train_shards": train, "data.max_corrupt_fraction": 0.1})
    with pytest.raises(
        DataFormatError,
        match=r"2 of 12 clips of the train split are corrupt, more than "
        r"data.max_corrupt_fraction=0.1",
    ) as exc:
        _epochs(dm, 1)
    assert str(train / shards.clips[0].shard) in str(exc.value)


# ----------------------------------------------------------------------------- 4: content checks


def _without_checksums(root: Path) -> None:
    """A manifest of format version 2 (no CRC-32s): only the content checks remain."""
    manifest = json.loads((root / S.MANIFEST).read_text())
    manifest["format_version"] = 2
    for c in manifest["clips"]:
        c.pop("crc32")
    (root / S.MANIFEST).write_text(json.dumps(manifest))


def test_corrupt_pose_and_scan_bytes_are_caught_by_content_checks_and_skipped(tiny_world, tmp_path):
    train = copy_folder(tiny_world["train"], tmp_path / "train")
    _without_checksums(train)
    shards = S.ShardSet(train)
    a, b = shards.clips[0], shards.clips[1]
    path, offset, size = clip_member(shards, a.key, "002.pose.npy")
    flip_byte(path, offset + size - 2, 0x7F)  # the exponent byte of the last translation entry -> ~1e180 or so
    with pytest.raises(DataFormatError, match="not a rigid pose") as exc:
        shards.read_clip(a)
    assert f"{a.key}.002.pose.npy" in str(exc.value)
    path, offset, size = clip_member(shards, b.key, "001.bin")
    flip_byte(path, offset + 3, 0x3F)  # the exponent byte of point 0's x
    with pytest.raises(DataFormatError, match="farther than 1000 m") as exc:
        shards.read_clip(b)
    assert f"{b.key}.001.bin" in str(exc.value)
    dm = _datamodule(tiny_world, tmp_path, **{"data.train_shards": train, "data.max_corrupt_fraction": 0.5})
    _epochs(dm, 1)
    assert dm.corrupt["train"] == {a.key, b.key}


def test_pose_files_must_be_rigid_in_readers_and_in_dvlo4d_metrics(tiny_world, tmp_path, capsys):
    gt = tmp_path / "gt"
    est = tmp_path / "est"
    gt.mkdir(), est.mkdir()
    poses = K.read_poses(tiny_world["kitti"] / "poses" / "00.txt")
    K.write_poses(gt / "00.txt", poses)
    bad = poses.copy()
    bad[5, :3, :3] = 7.0  # the rotation block of all 7.0
    K.write_poses(est / "00.txt", bad)
    with pytest.raises(DataFormatError, match=r"line 6: not a rigid pose: rotation is not orthonormal"):
        K.read_poses(est / "00.txt")
    assert cli_main(["metrics", "--gt", str(gt), "--est", str(est)]) == 2
    err = capsys.readouterr().err
    assert str(est / "00.txt") in err and "not a rigid pose" in err
    far = poses.copy()
    far[2, 0, 3] = 2.7e180
    K.write_poses(est / "00.txt", far)
    with pytest.raises(DataFormatError, match=r"line 3: .*translation of 2.7e\+180 m exceeds"):
        K.read_poses(est / "00.txt")
    K.write_poses(est / "00.txt", poses)
    assert cli_main(["metrics", "--gt", str(gt), "--est", str(est)]) == 0  # the good file scores


def test_dvlo4d_shards_refuses_non_rigid_poses_and_an_image_of_another_size(tiny_world, tmp_path):
    root = copy_folder(tiny_world["kitti"], tmp_path / "kitti")
    poses = K.read_poses(root / "poses" / "00.txt")
    poses[4, :3, :3] *= 7.0
    K.write_poses(root / "poses" / "00.txt", poses)
    with pytest.raises(DataFormatError, match="line 5: not a rigid pose") as exc:
        S.write_shards(
            S.WriteConfig(root=str(root), sequences=["00"], out=str(tmp_path / "a"), clip_len=4), progress=False
        )
    assert "poses/00.txt" in str(exc.value)
    image = root / "sequences" / "01" / "image_2" / "000007.png"
    h, w = K.read_image(image).shape[:2]
    K.write_image(image, np.zeros((h + 8, w, 3), np.uint8))
    with pytest.raises(
        DataFormatError,
        match=rf"image of {w} x {h + 8} px, but camera image_2's images are "
        rf"{w} x {h} px",
    ) as exc:
        S.write_shards(
            S.WriteConfig(root=str(root), sequences=["01"], out=str(tmp_path / "b"), clip_len=4), progress=False
        )
    assert str(image) in str(exc.value)


# ----------------------------------------------------------------------------- 5: labels


def test_an_unlabeled_training_sequence_is_an_error_at_fit_setup(tiny_world, tmp_path):
    root = copy_folder(tiny_world["kitti"], tmp_path / "kitti")
    (root / "poses" / "00.txt").unlink()
    S.write_shards(
        S.WriteConfig(root=str(root), sequences=["00", "01"], out=str(tmp_path / "s"), clip_len=4), progress=False
    )
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world, tmp_path, **{"data.train_shards": tmp_path / "s", "run.name": "unlabeled", **NO_VAL}
        ),
    )
    with pytest.raises(ConfigError, match=r"train sequence\(s\) 00 have no ground-truth poses"):
        fit(cfg)
    assert not (run_dir(cfg) / "checkpoints" / "last.ckpt").exists()


def test_a_run_that_ends_without_an_optimizer_step_is_an_error(tiny_world, tmp_path):
    class NoTargets(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            batch.rel_poses[:] = float("nan")

    cfg = load_config(
        TINY,
        tiny_overrides(tiny_world, tmp_path, **{"run.name": "nosteps", "trainer.limit_train_batches": 1, **NO_VAL}),
    )
    with pytest.raises(TrainingError, match=r"without a single optimizer step \(2 non-finite"):
        fit(cfg, [NoTargets()])


# ----------------------------------------------------------------------------- 6, 8: resume and checkpoints


TRAINED = {"run.name": "run", "trainer.limit_train_batches": 1, **NO_VAL}


@pytest.fixture(scope="module")
def trained_once(tiny_world, tmp_path_factory) -> Path:
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path_factory.mktemp("trained"), **TRAINED))
    fit(cfg)
    return run_dir(cfg)


@pytest.fixture
def trained(tiny_world, tmp_path, trained_once):
    """A finished 1-batch run, copied to tmp_path/run (run.root is a key a resume may change)."""
    shutil.copytree(trained_once, tmp_path / "run")
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **TRAINED))
    return {"cfg": cfg, "base": TRAINED, "root": run_dir(cfg), "world": tiny_world, "tmp": tmp_path}


def _cfg(trained, **extra):
    return load_config(TINY, tiny_overrides(trained["world"], trained["tmp"], **{**trained["base"], **extra}))


def test_a_fresh_start_into_an_existing_run_is_refused(trained):
    before = (trained["root"] / "checkpoints" / "last.ckpt").read_bytes()
    with pytest.raises(
        ConfigError,
        match=r"already holds a run \(.*checkpoints/last.ckpt.*resume it with "
        r"run.ckpt_path=last",
    ):
        fit(_cfg(trained))
    assert (trained["root"] / "checkpoints" / "last.ckpt").read_bytes() == before  # not overwritten


@pytest.mark.slow
def test_resume_refuses_a_changed_config_unless_allowed_and_keeps_each_starts_config(trained):
    root = trained["root"]
    with pytest.raises(
        ConfigError,
        match=r"differs from the checkpoint's in 2 key\(s\): data.batch_size: 2 -> 4; "
        r"optim.lr: 0.001 -> 0.002",
    ):
        fit(_cfg(trained, **{"run.ckpt_path": "last", "data.batch_size": 4, "optim.lr": 0.002}))
    (root / "checkpoints" / ".last.ckpt.x1y2.tmp").write_bytes(b"half a checkpoint")  # left by a kill
    # a safe key (more epochs) resumes without the flag; the stale temporary is cleaned
    trainer, _ = fit(_cfg(trained, **{"run.ckpt_path": "last", "trainer.max_epochs": 2}))
    assert trainer.current_epoch == 2 and trainer.global_step == 4
    assert not list((root / "checkpoints").glob("*.tmp"))
    # the user says so: resumes with the changed key
    trainer, _ = fit(
        _cfg(
            trained,
            **{"run.ckpt_path": "last", "trainer.max_epochs": 3, "optim.lr": 0.002, "run.allow_config_change": True},
        )
    )
    assert trainer.global_step == 6
    starts = sorted((root / "configs").glob("start-*.yaml"))
    assert [p.name for p in starts] == ["start-000.yaml", "start-001.yaml", "start-002.yaml"]
    assert [load_config(p).trainer.max_epochs for p in starts] == [1, 2, 3]
    assert load_config(root / "config.yaml").optim.lr == 0.002  # config.yaml: the latest start


def test_a_resume_that_changes_the_networks_sizes_is_refused_even_when_allowed(trained):
    """run.allow_config_change lets a resume change keys, not the shapes of the weights: the
    state_dict size mismatch was a traceback (exit 1) after Lightning had started."""
    cfg = _cfg(trained, **{"run.ckpt_path": "last", "model.head_hidden": 32, "run.allow_config_change": True})
    with pytest.raises(ConfigError, match=r"its network does not fit this config's \(size mismatch for net\.") as err:
        fit(cfg)
    assert "not even with run.allow_config_change=true" in str(err.value)


def test_a_last_ckpt_that_is_a_folder_is_passed_over_for_the_newest_good_checkpoint(trained, caplog):
    """It was an UnboundLocalError traceback: the file could not be opened before the zip check."""
    ckpts = trained["root"] / "checkpoints"
    (ckpts / "last.ckpt").rename(ckpts / "epoch000-good.ckpt")
    (ckpts / "last.ckpt").mkdir()
    with caplog.at_level(logging.WARNING):
        assert resolve_ckpt_path(_cfg(trained, **{"run.ckpt_path": "last"}), trained["root"]) == str(
            ckpts / "epoch000-good.ckpt"
        )
    assert f"{ckpts / 'last.ckpt'}: a folder, not a checkpoint file" in caplog.text


def test_a_damaged_last_ckpt_is_named_and_the_newest_good_checkpoint_resumes(trained, caplog):
    ckpts = trained["root"] / "checkpoints"
    last = ckpts / "last.ckpt"
    good = ckpts / "epoch000-trel0.000.ckpt"
    shutil.copy(last, good)
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])  # truncated by a full disk
    cfg = _cfg(trained, **{"run.ckpt_path": "last"})
    with caplog.at_level(logging.WARNING, logger="dvlo4d.training.resume"):
        assert resolve_ckpt_path(cfg, trained["root"]) == str(good)
    assert f"{last}: truncated checkpoint (a zip archive without its end" in caplog.text and str(good) in caplog.text
    good.unlink()
    last.write_bytes(b"")
    with pytest.raises(DataFormatError, match=r"no checkpoint of this run loads: .*last.ckpt: empty file \(0 bytes\)"):
        fit(cfg)
    explicit = _cfg(trained, **{"run.ckpt_path": str(last)})
    with pytest.raises(DataFormatError, match=r"last.ckpt: empty file"):
        fit(explicit)


def test_checkpoints_follow_the_umask(tmp_path, trained):
    assert (trained["root"] / "checkpoints" / "last.ckpt").stat().st_mode & 0o777 == 0o666 & ~_umask()
    for mask, mode in ((0o027, 0o640), (0o002, 0o664)):
        old = os.umask(mask)
        try:
            AtomicCheckpointIO().save_checkpoint({"x": torch.zeros(1)}, tmp_path / f"m{mask}.ckpt")
        finally:
            os.umask(old)
        assert (tmp_path / f"m{mask}.ckpt").stat().st_mode & 0o777 == mode


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_evaluate_names_a_missing_checkpoint_and_an_unknown_sequence(trained, capsys):
    val, out = str(trained["world"]["val"]), str(trained["tmp"] / "eval")
    assert cli_main(["evaluate", "--ckpt", "nope/last.ckpt", "--shards", val, "--out", out, "--no-progress"]) == 2
    assert "nope/last.ckpt: checkpoint not found" in capsys.readouterr().err
    ckpt = str(trained["root"] / "checkpoints" / "last.ckpt")
    assert (
        cli_main(["evaluate", "--ckpt", ckpt, "--shards", val, "--sequences", "99", "--out", out, "--no-progress"]) == 2
    )
    assert "sequence(s) 99 not in this shard set (it has 08)" in capsys.readouterr().err


# ----------------------------------------------------------------------------- 8: config values


@pytest.mark.parametrize(
    "override,message",
    [
        ("data.batch_size=-3", "data.batch_size=-3 must be >= 1"),
        ("data.sub_clip_len=0", "data.sub_clip_len=0 must be >= 1"),
        ("data.max_corrupt_fraction=1.5", "data.max_corrupt_fraction=1.5 must be in [0, 1]"),
        ("trainer.max_time=10min", "trainer.max_time='10min' must be \"DD:HH:MM:SS\""),
        # issue 44, minor: these wrote outside run.root, or were tracebacks
        ("run.name=../x", "run.name='../x' must be a folder name under run.root"),
        ("run.name=/abs", "run.name='/abs' must be a folder name under run.root"),
        (
            "trainer.max_time=${oc.env:DVLO4D_TEST_UNSET}",
            "cannot resolve config key 'trainer.max_time': KeyError raised while resolving interpolation: "
            "\"Environment variable 'DVLO4D_TEST_UNSET' not found\"",
        ),
    ],
)
def test_out_of_range_config_values_are_refused_by_dvlo4d_config(override, message, capsys):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_config(TINY, [override])
    assert cli_main(["config", "--config", str(TINY), override]) == 2
    assert message in capsys.readouterr().err


def test_a_value_where_a_section_belongs_names_the_section(tmp_path, capsys):
    """``run: [1, 2]`` said "bad config key '': None"."""
    bad = tmp_path / "bad.yaml"
    bad.write_text("run: [1, 2]\n")
    assert cli_main(["config", "--config", str(bad)]) == 2
    assert f"{bad}: bad config key 'run': must be a section (key: value lines), got list" in capsys.readouterr().err


@pytest.mark.slow
def test_resuming_a_finished_run_says_so_and_how_to_train_on(trained, caplog):
    """A resume of a run at its trainer.max_epochs exited 0 having trained nothing,
    without a word."""
    before = (trained["root"] / "checkpoints" / "last.ckpt").read_bytes()
    with caplog.at_level(logging.WARNING, logger="dvlo4d.training.train"):
        trainer, _ = fit(_cfg(trained, **{"run.ckpt_path": "last"}))
    assert "nothing to train: " in caplog.text and "trainer.max_epochs=" in caplog.text
    assert "resume with a larger trainer.max_epochs" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dvlo4d.training.train"):  # training on: no such line
        fit(_cfg(trained, **{"run.ckpt_path": "last", "trainer.max_epochs": trainer.max_epochs + 1}))
    assert "nothing to train" not in caplog.text
    assert (trained["root"] / "checkpoints" / "last.ckpt").read_bytes() != before
