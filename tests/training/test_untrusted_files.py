"""Untrusted files cannot run code.

A crafted checkpoint whose full unpickling creates a file is refused by every loader (``dvlo4d
evaluate``, ``Odometry.from_checkpoint``, resume through ``run.ckpt_path``) and the file is not
created; the opt-ins load it. A manifest whose shard names or sequence ids are not plain names
is refused naming the manifest and the entry (locally, and behind a ``pipe:`` command, which
needs ``data.allow_pipe``); wrong JSON types name the file and the field.
"""

from __future__ import annotations

import fractions
import json
import shutil
from pathlib import Path

import pytest
import torch

from dvlo4d import cli
from dvlo4d.checkpoint import (
    UntrustedCheckpointError,
    checkpoint_problem,
    load_checkpoint,
    load_trained,
    unsafe_globals,
)
from dvlo4d.config import load_config, to_dict
from dvlo4d.data.remote import RemoteShardSet
from dvlo4d.data.shards import FORMAT, FORMAT_VERSION, ShardSet, WriteConfig
from dvlo4d.errors import ConfigError, DataFormatError
from dvlo4d.evaluation.evaluate import evaluate
from dvlo4d.model.predict import TrainedNetwork
from dvlo4d.odometry import Odometry
from dvlo4d.training.lit import DVLO4DModule
from dvlo4d.training.resume import resolve_ckpt_path
from dvlo4d.training.train import fit
from tests.helpers.paths import REPO

TINY = REPO / "conf" / "experiment" / "tiny.yaml"


class _Plant:
    """Pickles as the call ``open(path, "w")``: unpickling it fully creates ``path``."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


@pytest.fixture
def crafted(tmp_path) -> dict[str, Path]:
    """A checkpoint-shaped file that creates ``marker`` when fully unpickled."""
    marker = tmp_path / "planted.txt"
    ckpt = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "loops": {}, "hyper_parameters": {"config": {}}, "payload": _Plant(marker)}, ckpt)
    assert not marker.exists()
    return {"ckpt": ckpt, "marker": marker}


def _plain_checkpoint(path: Path, **extra: object) -> Path:
    """A loadable checkpoint of the tiny model (weights and config, no training), plus ``extra``."""
    module = DVLO4DModule(to_dict(load_config(TINY)))
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "loops": {},
            "epoch": 0,
            "global_step": 0,
            "pytorch-lightning_version": "2.6.0",
            **extra,
        },
        path,
    )
    return path


def test_the_crafted_checkpoint_runs_code_when_fully_unpickled_and_only_then(crafted):
    assert unsafe_globals(crafted["ckpt"]) and any("open" in g for g in unsafe_globals(crafted["ckpt"]))
    with pytest.raises(UntrustedCheckpointError, match=r"evil.ckpt: refused: this checkpoint needs .*open.*--x"):
        load_checkpoint(crafted["ckpt"], "--x")
    assert not crafted["marker"].exists()
    load_checkpoint(crafted["ckpt"], "--x", trust=True)  # the opt-in really unpickles (and runs the payload)
    assert crafted["marker"].exists()


def test_a_crafted_checkpoint_in_the_legacy_format_is_refused_too(tmp_path):
    marker, ckpt = tmp_path / "planted.txt", tmp_path / "legacy.ckpt"
    torch.save({"state_dict": {}, "payload": _Plant(marker)}, ckpt, _use_new_zipfile_serialization=False)
    assert unsafe_globals(ckpt) == []  # the zip scan cannot read it: the weights-only load refuses it
    with pytest.raises(
        UntrustedCheckpointError, match=r"legacy.ckpt: refused: this checkpoint needs (io|builtins)\.open"
    ):
        load_checkpoint(ckpt, "--x")
    assert not marker.exists()


def test_dvlo4d_evaluate_refuses_the_crafted_checkpoint_naming_the_flag(crafted, tiny_world, tmp_path, capsys):
    with pytest.raises(UntrustedCheckpointError, match="--trust-checkpoint"):
        load_trained(crafted["ckpt"])
    assert (
        cli.main(
            [
                "evaluate",
                "--ckpt",
                str(crafted["ckpt"]),
                "--shards",
                str(tiny_world["val"]),
                "--out",
                str(tmp_path / "out"),
                "--no-progress",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "evil.ckpt: refused" in err and "--trust-checkpoint" in err
    assert not crafted["marker"].exists() and not (tmp_path / "out").exists()


def test_odometry_from_checkpoint_refuses_the_crafted_checkpoint(crafted):
    with pytest.raises(UntrustedCheckpointError, match=r"io\.open|builtins\.open") as err:
        Odometry.from_checkpoint(crafted["ckpt"])
    assert "trust_checkpoint=True" in str(err.value)
    assert not crafted["marker"].exists()


def test_resume_refuses_the_crafted_checkpoint_explicit_or_as_last(crafted, tmp_path):
    cfg = load_config(TINY, [f"run.root={tmp_path / 'runs'}", f"run.ckpt_path={crafted['ckpt']}"])
    with pytest.raises(UntrustedCheckpointError, match=r"run\.trust_checkpoint=true"):
        fit(cfg)
    run = tmp_path / "runs" / "tiny" / "checkpoints"
    run.mkdir(parents=True)
    shutil.copy(crafted["ckpt"], run / "last.ckpt")
    last = load_config(TINY, [f"run.root={tmp_path / 'runs'}", "run.ckpt_path=last"])
    with pytest.raises(UntrustedCheckpointError, match=r"last\.ckpt: refused"):  # refused, not passed over
        resolve_ckpt_path(last, run.parent)
    assert not crafted["marker"].exists()


def test_a_legacy_non_zip_checkpoint_is_no_truncated_one(tmp_path):
    """A legacy (non-zip) torch.save file was called "probably truncated"
    (the memory-mapped load only reads the zip format); it loads now, and garbage is named as such."""
    plain = _plain_checkpoint(tmp_path / "plain.ckpt")
    legacy = tmp_path / "legacy.ckpt"
    torch.save(torch.load(plain, weights_only=True), legacy, _use_new_zipfile_serialization=False)
    assert legacy.read_bytes()[:2] != b"PK" and checkpoint_problem(legacy, "--x") is None
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint at all")
    assert checkpoint_problem(junk, "--x").startswith("unreadable file (neither torch.save's zip format")


def test_a_plain_checkpoint_loads_weights_only_and_an_extra_type_needs_the_opt_in(tmp_path):
    plain = _plain_checkpoint(tmp_path / "plain.ckpt")
    assert unsafe_globals(plain) == [] and checkpoint_problem(plain, "--x") is None
    assert isinstance(load_trained(plain), TrainedNetwork)
    odd = _plain_checkpoint(tmp_path / "odd.ckpt", extra=fractions.Fraction(1, 3))
    with pytest.raises(UntrustedCheckpointError, match=r"fractions\.Fraction.*--trust-checkpoint"):
        load_trained(odd)
    assert isinstance(load_trained(odd, trust=True), TrainedNetwork)
    with pytest.raises(UntrustedCheckpointError, match=r"fractions\.Fraction.*trust_checkpoint=True"):
        Odometry.from_checkpoint(odd)
    assert isinstance(Odometry.from_checkpoint(odd, trust_checkpoint=True), Odometry)


def test_run_trust_checkpoint_lets_resume_read_an_extra_type(tmp_path):
    odd = _plain_checkpoint(tmp_path / "odd.ckpt", extra=fractions.Fraction(1, 3))
    cfg = load_config(TINY, [f"run.ckpt_path={odd}"])
    with pytest.raises(UntrustedCheckpointError):
        resolve_ckpt_path(cfg, tmp_path)
    trusted = load_config(TINY, [f"run.ckpt_path={odd}", "run.trust_checkpoint=true"])
    assert resolve_ckpt_path(trusted, tmp_path) == str(odd)


# ----------------------------------------------------------------------------- manifests


def _manifest(folder: Path, shard: str = "set-000000.tar", seq: str = "08") -> Path:
    """A small, well-formed sequences manifest in ``folder`` (one clip of 2 frames, no tar)."""
    folder.mkdir(parents=True, exist_ok=True)
    eye = [[float(i == j) for j in range(4)] for i in range(4)]
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": "sequences",
        "clip_len": 1,
        "stride": 1,
        "created": {"dataset": "kitti"},
        "notes": [],
        "sequences": {
            seq: {
                "num_frames": 2,
                "labeled": True,
                "num_clips": 1,
                "Tr": eye,
                "cameras": [{"name": "image_2", "lidar_to_image": eye[:3], "image_ext": "png", "image_size": [4, 4]}],
            }
        },
        "shards": [{"name": shard, "bytes": 2048, "num_clips": 1}],
        "clips": [
            {
                "key": f"{seq}_000000",
                "shard": shard,
                "sequence": seq,
                "first_frame": 0,
                "num_frames": 2,
                "offset": 0,
                "bytes": 2048,
                "members": [["meta.json", 512, 10]],
                "crc32": [0],
            }
        ],
    }
    path = folder / "manifest.json"
    path.write_text(json.dumps(manifest))
    return path


def test_a_well_formed_manifest_passes_the_checks_and_only_misses_its_tar(tmp_path):
    _manifest(tmp_path / "set")
    with pytest.raises(DataFormatError, match=r"set-000000.tar: shard listed in the manifest is missing"):
        ShardSet(tmp_path / "set")


@pytest.mark.parametrize(
    "name",
    [
        "../outside.tar",
        "/etc/passwd",
        "a|touch x.tar",
        "a;rm -rf x.tar",
        "a b.tar",
        "$(id).tar",
        "sub/dir.tar",
        "-flag.tar",
        "..",
    ],
)
def test_a_shard_name_that_is_not_a_plain_file_name_is_refused_naming_the_entry(tmp_path, name):
    path = _manifest(tmp_path / "set", shard=name)
    with pytest.raises(DataFormatError, match="not a plain file name") as err:
        ShardSet(tmp_path / "set")
    assert str(err.value).startswith(f"{path}: shards[0].name: {name!r}")


def test_a_sequence_id_with_a_path_is_refused_before_evaluate_writes_anything(tmp_path, capsys):
    path = _manifest(tmp_path / "set", seq="../../escaped")
    with pytest.raises(DataFormatError, match=r"sequences\['../../escaped'\]: the sequence id must be") as err:
        ShardSet(tmp_path / "set")
    assert str(err.value).startswith(str(path))
    out = tmp_path / "deep" / "er" / "out"
    assert (
        cli.main(
            [
                "evaluate",
                "--ckpt",
                str(tmp_path / "none.ckpt"),
                "--shards",
                str(tmp_path / "set"),
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 2
    )  # every sequence of the set
    assert f"{path}: sequences['../../escaped']" in capsys.readouterr().err
    for source in ({"shards": tmp_path / "set"}, {"kitti_root": tmp_path}):
        with pytest.raises(ConfigError, match="cannot name an output file"):
            evaluate(tmp_path / "none.ckpt", ["../../escaped"], out, progress=False, **source)
    assert not (tmp_path / "deep").exists() and not list(tmp_path.glob("*.txt"))


def test_a_pipe_command_never_runs_a_manifest_shard_name(tmp_path):
    marker = tmp_path / "ran.txt"
    _manifest(tmp_path / "set", shard=f"x.tar;touch {marker}")
    with pytest.raises(DataFormatError, match=r"manifest.json: shards\[0\].name: .*not a plain file name"):
        RemoteShardSet(f"pipe:cat {tmp_path / 'set'}/")
    assert not marker.exists()


def test_pipe_sources_need_data_allow_pipe(tmp_path, capsys):
    spec = f"data.train_shards=pipe:cat {tmp_path}/x-{{0..1}}.tar"
    with pytest.raises(ConfigError, match=r"data.train_shards=.*pipe: command.*data.allow_pipe=true"):
        load_config(TINY, [spec])
    assert cli.main(["config", "--config", str(TINY), spec]) == 2
    assert "data.allow_pipe=true" in capsys.readouterr().err
    assert load_config(TINY, [spec, "data.allow_pipe=true"]).data.allow_pipe


@pytest.mark.parametrize(
    "edit,field,kind",
    [
        (lambda m: m["clips"][0].update(offset="0"), "clips[0].offset", "an integer"),
        (lambda m: m["clips"][0].update(members=[["meta.json", 512]]), "clips[0].members[0]", "[suffix, offset, size]"),
        (lambda m: m["sequences"]["08"].update(labeled="yes"), "sequences['08'].labeled", "a boolean"),
        (lambda m: m["sequences"]["08"].update(num_frames=2.5), "sequences['08'].num_frames", "an integer"),
        (
            lambda m: m["sequences"]["08"]["cameras"][0].update(lidar_to_image=[[1, 2]]),
            "sequences['08'].cameras[0].lidar_to_image",
            "a 3 x 4 list of numbers",
        ),
        (lambda m: m.update(shards={}), "shards", "a list"),
        (lambda m: m["shards"][0].update(name=7), "shards[0].name", "a string"),
        (lambda m: m["shards"][0].pop("num_clips"), "shards[0].num_clips", "missing"),
        (lambda m: m["clips"].append("08_000001"), "clips[1]", "an object"),
    ],
)
def test_wrong_json_types_in_a_manifest_name_the_file_and_the_field(tmp_path, edit, field, kind):
    path = _manifest(tmp_path / "set")
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
    with pytest.raises(DataFormatError) as err:
        ShardSet(tmp_path / "set")
    assert str(err.value).startswith(f"{path}: {field}: ") and kind in str(err.value)


def test_a_manifest_that_is_not_an_object_is_named(tmp_path):
    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "manifest.json").write_text("[1, 2]")
    with pytest.raises(DataFormatError, match=r"manifest.json: the manifest must be a JSON object, got list"):
        ShardSet(tmp_path / "set")


def test_dvlo4d_shards_refuses_an_output_folder_whose_name_cannot_name_shards(tmp_path):
    with pytest.raises(ConfigError, match="starts every shard file name"):
        WriteConfig(root=str(tmp_path), sequences=["00"], out=str(tmp_path / "my shards;x")).validate()
    WriteConfig(root=str(tmp_path), sequences=["00"], out=str(tmp_path / "kitti_train-v2")).validate()


def test_a_pipe_command_quotes_the_shard_name_it_is_given():
    from dvlo4d.data.remote import parse_spec

    spec = parse_spec("pipe:cat /data/set/")
    assert spec.url("train-000000.tar") == "pipe:cat /data/set/train-000000.tar"  # plain names unchanged
    assert spec.url("x.tar; touch /tmp/owned") == "pipe:cat /data/set/'x.tar; touch /tmp/owned'"
    assert parse_spec("http://h/set/").url("a b.tar") == "http://h/set/a b.tar"  # only commands are quoted
