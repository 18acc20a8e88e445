"""Clip shards: exact round trip against the KITTI source, manifest, resume, webdataset compatibility,
sequence shards, and errors for missing/mismatched files."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from dvlo4d.data import kitti as K
from dvlo4d.data import shards as S
from dvlo4d.data.shards import writer as shard_writer
from dvlo4d.errors import ConfigError, DataFormatError
from dvlo4d.geometry import se3_inverse
from tests.helpers.kitti_files import make_calib, make_kitti, write
from tests.helpers.paths import KITTI_TR_04_10


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("kitti")
    return root, make_kitti(root, {"00": 14, "01": 9, "02": 3})


def test_round_trip_is_exact_and_manifest_matches_files(kitti_root, tmp_path):
    root, truth = kitti_root
    out = tmp_path / "train"
    notes = []
    manifest = S.write_shards(
        S.WriteConfig(str(root), ["00", "01", "02"], str(out), 4, shard_size=40_000), progress=False, log=notes.append
    )
    # 00: 14 frames -> clips at 0, 4, 8 (frame 13 uncovered); 01: 9 frames -> 0, 4; 02: too short
    assert [c["key"] for c in manifest["clips"]] == ["00_000000", "00_000004", "00_000008", "01_000000", "01_000004"]
    assert any("02" in n and "shorter than one clip" in n for n in notes)
    assert any("00" in n and "last 1 of 14" in n for n in notes)
    assert "02" not in manifest["sequences"] and manifest["sequences"]["00"]["num_frames"] == 14
    assert len(manifest["shards"]) > 1, "a small shard size must roll over to several shards"
    assert sorted(p.name for p in out.glob("*.tar")) == [s["name"] for s in manifest["shards"]]
    assert all(s["name"].startswith("train-") for s in manifest["shards"])
    for s in manifest["shards"]:
        assert (out / s["name"]).stat().st_size == s["bytes"]
    assert list(S.iter_clip_keys(out)) == [c["key"] for c in manifest["clips"]]
    assert json.loads((out / "manifest.json").read_text()) == manifest
    assert not list(out.glob("*.tmp")) and not (out / S.PARTIAL_MANIFEST).exists()

    shards = S.ShardSet(out)
    for entry in shards.clips:
        raw = shards.read_clip(entry)
        t = truth[entry.sequence]
        frames = range(entry.first_frame, entry.first_frame + entry.num_frames)
        assert list(raw.frame_index) == list(frames)
        for i, f in enumerate(frames):
            assert np.array_equal(raw.scans[i], t["scans"][f]) and raw.scans[i].dtype == np.float32
            assert len(raw.images[i]) == 1 and np.array_equal(raw.images[i][0], t["images"][f])
        expect = se3_inverse(t["P"][frames.start : frames.stop - 1]) @ t["P"][frames.start + 1 : frames.stop]
        assert np.abs(raw.rel_poses - expect).max() < 1e-6
        assert np.array_equal(raw.lidar_to_image, (make_calib().P2 @ KITTI_TR_04_10)[None])
        assert np.array_equal(raw.Tr, KITTI_TR_04_10)
        part = shards.read_clip(entry, 2, 4)  # a sub-range: frames 2..3, one pair
        assert list(part.frame_index) == list(frames[2:4]) and np.array_equal(part.rel_poses[0], raw.rel_poses[2])


def test_shards_are_standard_webdataset(kitti_root, tmp_path):
    wds = pytest.importorskip("webdataset")
    root, truth = kitti_root
    out = tmp_path / "w"
    manifest = write(root, out, ["00"], shard_size=60_000)
    urls = [str(out / s["name"]) for s in manifest["shards"]]
    samples = list(wds.WebDataset(urls, shardshuffle=False, empty_check=False))
    assert [s["__key__"] for s in samples] == [c["key"] for c in manifest["clips"]]
    first = samples[1]
    meta = json.loads(first["meta.json"])
    assert meta["first_frame"] == 4 and meta["frame_index"] == [4, 5, 6, 7, 8]
    assert np.array_equal(K.decode_velodyne(first["002.bin"]), truth["00"]["scans"][6])
    assert np.array_equal(K.decode_image(first["002.png"]), truth["00"]["images"][6])
    assert set(first) >= {f"{p:03d}.{e}" for p in range(5) for e in ("bin", "png", "pose.npy")}


def test_stride_and_sequence_shards(kitti_root, tmp_path):
    root, truth = kitti_root
    m = write(root, tmp_path / "s2", ["01"], clip_len=4, stride=2)
    assert [c["first_frame"] for c in m["clips"]] == [0, 2, 4]
    seqs = write(root, tmp_path / "seq", ["00", "01"], clip_len=4, kind="sequences")
    # 00: 13 pairs -> chunks of 4, 4, 4, 1 pairs; 01: 8 pairs -> 4, 4
    assert [(c["first_frame"], c["num_frames"]) for c in seqs["clips"] if c["sequence"] == "00"] == [
        (0, 5),
        (4, 5),
        (8, 5),
        (12, 2),
    ]
    shards = S.ShardSet(tmp_path / "seq")
    whole = shards.read_frames("00", 0, 13)  # across all four chunks
    assert list(whole.frame_index) == list(range(14))
    assert all(np.array_equal(a, b) for a, b in zip(whole.scans, truth["00"]["scans"]))
    P = truth["00"]["P"]
    assert np.abs(whole.rel_poses - se3_inverse(P[:-1]) @ P[1:]).max() < 1e-6
    mid = shards.read_frames("00", 3, 9)
    assert list(mid.frame_index) == list(range(3, 10)) and len(mid.rel_poses) == 6
    with pytest.raises(ConfigError):
        write(root, tmp_path / "bad", ["00"], clip_len=4, stride=2, kind="sequences")


def test_unlabeled_sequence_has_no_poses(tmp_path):
    make_kitti(tmp_path / "k", {"11": 6}, labeled=False)
    notes = []
    S.write_shards(S.WriteConfig(str(tmp_path / "k"), ["11"], str(tmp_path / "u"), 4), progress=False, log=notes.append)
    # issue 41.6: written silently before; fit refused them only hours and gigabytes later
    assert any("sequence 11 has no ground-truth poses" in n and "dvlo4d fit refuses them" in n for n in notes)
    shards = S.ShardSet(tmp_path / "u")
    raw = shards.read_clip(shards.clips[0])
    assert raw.rel_poses is None and not any(m[0].endswith("pose.npy") for m in shards.clips[0].members)


def test_interrupted_write_resumes_and_never_looks_complete(kitti_root, tmp_path, monkeypatch):
    root, _ = kitti_root
    out = tmp_path / "r"
    reference = write(root, tmp_path / "ref", ["00", "01"], shard_size=40_000)
    real = S.clip_members
    calls = {"n": 0}

    def failing(seq, plan, cameras):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt  # killed while writing the 4th clip
        return real(seq, plan, cameras)

    monkeypatch.setattr(shard_writer, "clip_members", failing)
    with pytest.raises(KeyboardInterrupt):
        write(root, out, ["00", "01"], shard_size=40_000)
    assert not (out / "manifest.json").exists()
    with pytest.raises(DataFormatError, match="interrupted"):
        S.ShardSet(out)
    partial = json.loads((out / S.PARTIAL_MANIFEST).read_text())
    done = {s["name"] for s in partial["shards"]}
    assert all((out / n).is_file() for n in done)
    assert {p.name for p in out.glob("*.tar")} == done  # the half-written shard is only a .tmp
    monkeypatch.setattr(shard_writer, "clip_members", real)
    calls["n"] = 0
    resumed = write(root, out, ["00", "01"], shard_size=40_000)
    rename = {"shard": lambda v: v.split("-")[-1]}
    assert [{k: rename.get(k, lambda v: v)(v) for k, v in c.items()} for c in resumed["clips"]] == [
        {k: rename.get(k, lambda v: v)(v) for k, v in c.items()} for c in reference["clips"]
    ]
    for s in resumed["shards"]:
        assert (out / s["name"]).read_bytes() == (tmp_path / "ref" / s["name"].replace("r-", "ref-")).read_bytes()
    assert write(root, out, ["00", "01"], shard_size=40_000) == {**resumed, "complete": True}
    with pytest.raises(ConfigError, match="different config"):
        write(root, out, ["00"], shard_size=40_000)


def test_missing_shard_and_manifest_mismatch_are_errors(kitti_root, tmp_path):
    root, _ = kitti_root
    out = tmp_path / "m"
    manifest = write(root, out, ["00"], shard_size=40_000)
    (out / manifest["shards"][-1]["name"]).unlink()
    with pytest.raises(DataFormatError, match="missing"):
        S.ShardSet(out)
    out2 = tmp_path / "m2"
    write(root, out2, ["00"])
    m = json.loads((out2 / "manifest.json").read_text())
    m["format_version"] = 99
    (out2 / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataFormatError, match="v99"):
        S.ShardSet(out2)
    out3 = tmp_path / "m3"
    write(root, out3, ["00", "01"])
    m = json.loads((out3 / "manifest.json").read_text())
    m["clips"][0]["members"][1][1] += 512  # the offset of a member no longer matches the tar
    (out3 / "manifest.json").write_text(json.dumps(m))
    shards = S.ShardSet(out3)
    with pytest.raises(DataFormatError, match="manifest mismatch|bad tar header"):
        shards.read_clip(shards.clips[0])
    with pytest.raises(DataFormatError, match="not in this shard set"):
        shards.clips_of(["05"])


def test_truncated_shard_member_raises_data_format_error(kitti_root, tmp_path):
    root, _ = kitti_root
    out = tmp_path / "t"
    manifest = write(root, out, ["01"])
    shard = out / manifest["shards"][0]["name"]
    last = S.ClipEntry.from_dict(manifest["clips"][-1])
    suffix, offset, size = last.members[-2]  # the last frame's png
    shards = S.ShardSet(out)  # opened before the damage (truncated while a job runs)
    with open(shard, "r+b") as f:
        f.truncate(offset + size // 2)
    with pytest.raises(DataFormatError, match=r"the manifest says"):  # a fresh open refuses it at once
        S.ShardSet(out)
    shards.read_clip(S.ClipEntry.from_dict(manifest["clips"][0]))  # the first clip is intact
    with pytest.raises(DataFormatError, match=r"truncated member") as exc:
        shards.read_clip(last)
    assert str(shard) in str(exc.value) and suffix in str(exc.value)
    with tarfile.open(out / manifest["shards"][0]["name"], "r:") as tar:  # still a readable tar prefix
        assert tar.next() is not None


@pytest.mark.slow
def test_cli_writes_shards(kitti_root, tmp_path):
    root, _ = kitti_root
    out = tmp_path / "cli"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "dvlo4d.cli",
            "shards",
            "--kitti-root",
            str(root),
            "--sequences",
            "00-02",
            "--out",
            str(out),
            "--clip-len",
            "4",
            "--shard-size",
            "50kB",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["clips"] == 5 and summary["shards"] == len(list(out.glob("cli-*.tar")))
    assert "02" in res.stderr and "shorter than one clip" in res.stderr
    # the manifest lists only what it holds: 02 is in the notes, not among the sequences
    assert sorted(summary["sequences"]) == ["00", "01"] and any("02" in n for n in summary["notes"])
    assert summary["sequences"]["01"] == {
        "num_frames": 9,
        "num_clips": 2,
        "cameras": 1,
        "source": str(root / "sequences" / "01"),
    }


@pytest.mark.parametrize(
    "text,value",
    [("1GB", 10**9), ("500MB", 5 * 10**8), ("2e9", 2 * 10**9), ("64KiB", 65536), ("50kB", 50_000), ("123", 123)],
)
def test_parse_size(text, value):
    assert S.parse_size(text) == value


def test_clip_keys_have_no_dots():
    assert S.clip_key("05", 1200) == "05_001200"
    with pytest.raises(ValueError):
        S.clip_key("0.5", 0)


def test_a_one_frame_sequence_is_left_out_of_the_manifest_and_an_old_listing_is_named(tmp_path):
    """``shards --kind sequences`` said "not written" for a one-frame sequence but
    listed it in the manifest; reading it then died in read_frames."""
    make_kitti(tmp_path / "k", {"03": 5, "04": 1})
    notes = []
    cfg = S.WriteConfig(str(tmp_path / "k"), ["03", "04"], str(tmp_path / "s"), 4, kind="sequences")
    m = S.write_shards(cfg, progress=False, log=notes.append)
    assert sorted(m["sequences"]) == ["03"] and {c["sequence"] for c in m["clips"]} == {"03"}
    assert any("sequence 04: 1 frame(s), no frame pair" in n for n in notes) and m["notes"] == notes
    with pytest.raises(DataFormatError, match="04 not in this shard set"):
        S.ShardSet(tmp_path / "s").clips_of(["04"])
    # a manifest written before the fix lists the sequence without chunks: named, not a crash
    path = tmp_path / "s" / "manifest.json"
    old = json.loads(path.read_text())
    old["sequences"]["04"] = {**old["sequences"]["03"], "num_frames": 1, "num_clips": 0}
    path.write_text(json.dumps(old))
    with pytest.raises(DataFormatError, match="sequence 04: 1 frame\\(s\\) and no chunk: too short to pair"):
        S.ShardSet(tmp_path / "s").sequence_clips("04")


def test_a_set_with_nothing_to_write_is_an_error_and_leaves_no_folder(tmp_path):
    make_kitti(tmp_path / "k", {"04": 1})
    with pytest.raises(ConfigError, match="no clip to write for sequence\\(s\\) 04: sequence 04: 1 frame"):
        write(tmp_path / "k", tmp_path / "s", ["04"], kind="sequences")
    assert not (tmp_path / "s").exists()


def test_a_full_disk_while_writing_shards_is_one_message(kitti_root, tmp_path, monkeypatch, capsys):
    """A full disk during ``dvlo4d shards`` was a traceback."""
    import errno

    from dvlo4d.cli import main as cli_main
    from dvlo4d.runtime import files

    root, _ = kitti_root
    real = files.os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a write() or fsync() raises it: no file

    monkeypatch.setattr(files.os, "fsync", full)
    code = cli_main(
        ["shards", "--kitti-root", str(root), "--sequences", "01", "--clip-len", "4", "--out", str(tmp_path / "s")]
    )
    monkeypatch.setattr(files.os, "fsync", real)
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    assert re.search(
        f"error: {tmp_path / 's'}/[^ ]+: cannot write: no space is left on the device \\(ENOSPC\\)", err
    ), err


def test_a_wrong_kitti_root_shows_the_expected_layout(kitti_root, tmp_path):
    """A wrong --kitti-root said only "sequence folder not found"."""
    root, _ = kitti_root
    with pytest.raises(
        DataFormatError, match=f"{tmp_path} has no sequences/ folder.*ROOT/sequences/00/.*ROOT/poses/00.txt"
    ):
        K.open_sequence(tmp_path, "00")
    with pytest.raises(DataFormatError, match="sequences holds 00, 01, 02\\)"):
        K.open_sequence(root, "07")
