"""Reading a shard set (:mod:`.format`): :class:`ShardSet` opens and checks a set's manifest and
shard files, and reads any clip, or any stretch of a sequence across chunks, with one seek and one
contiguous read per clip; every member is checked (tar header, CRC-32, content) as it is decoded."""

from __future__ import annotations

import os
import tarfile
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.data.shards.format import (
    BLOCK,
    MANIFEST,
    PARTIAL_MANIFEST,
    ClipEntry,
    RawClip,
    check_image_size,
    decode_pose,
    frame_suffixes,
    image_suffix,
)
from dvlo4d.data.shards.manifest import check_references, parse_manifest
from dvlo4d.data.sources import CameraModel
from dvlo4d.errors import DataFormatError


class ShardSet:
    """A written shard set: the validated manifest and random access to clips and frames."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            partial = (self.root / PARTIAL_MANIFEST).is_file()
            hint = (
                " (writing was interrupted; re-run the same `dvlo4d shards` command)"
                if partial
                else f": no shard set in {self.root}; write one with `dvlo4d shards --kitti-root DATA --sequences "
                f"00-03 --out {self.root}` (training clips; add `--kind sequences` for evaluation and "
                f"validation), DATA a KITTI folder or a `dvlo4d synth` world"
            )
            raise DataFormatError(path, f"manifest not found{hint}")
        self._load(path.read_text(), path)

    def _load(self, text: str, path: str | os.PathLike) -> None:
        """Parse and validate the manifest ``text`` read from ``path`` (also used by remote sets):
        every field of its JSON type, shard names plain file names and sequence ids plain ids
        (:mod:`.manifest`), so no entry reaches outside the set's folder (or into a command); then
        the shard files against their records."""
        self.manifest = parse_manifest(text, path)
        self.clips = [ClipEntry.from_dict(c) for c in self.manifest["clips"]]
        self._check_shard_files({s["name"]: s for s in self.manifest["shards"]})
        check_references(self.manifest, self.clips, path)
        self._by_sequence: dict[str, list[ClipEntry]] = {}
        for c in sorted(self.clips, key=lambda c: (c.sequence, c.first_frame)):
            self._by_sequence.setdefault(c.sequence, []).append(c)

    def _check_shard_files(self, shards: dict[str, dict]) -> None:
        """Every shard the manifest lists exists, is not empty and has the size the manifest
        recorded (``shards``: name -> manifest record)."""
        for name, info in shards.items():
            shard = self.root / name
            if not shard.is_file():
                kind = (
                    "is a folder"
                    if shard.is_dir()
                    else "is a symbolic link to nothing readable"
                    if shard.is_symlink()
                    else "is missing"
                )
                raise DataFormatError(shard, f"shard listed in the manifest {kind}")
            size = shard.stat().st_size
            if size == 0:
                raise DataFormatError(shard, "empty shard (0 bytes); re-write the set with `dvlo4d shards --overwrite`")
            if "bytes" in info and size != int(info["bytes"]):
                raise DataFormatError(
                    shard,
                    f"{size} bytes, the manifest says {int(info['bytes'])}: the shard was "
                    f"changed, truncated or replaced after writing; re-write the set with "
                    f"`dvlo4d shards --overwrite`",
                )

    def _read_bytes(self, shard: str, offset: int, size: int) -> bytes:
        """``size`` bytes of shard ``shard`` from byte ``offset`` (remote sets override this)."""
        return _read_range(self.root / shard, offset, size)

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def clip_len(self) -> int:
        return int(self.manifest["clip_len"])

    def cameras(self, sequence: str) -> list[CameraModel]:
        """The cameras of a sequence, in the order of the network's camera axis."""
        return [
            CameraModel(c["name"], np.asarray(c["lidar_to_image"], np.float64))
            for c in self.sequences[sequence]["cameras"]
        ]

    @property
    def num_cameras(self) -> int:
        """N_c, the same for every sequence of the set (else a DataFormatError)."""
        counts = {len(v["cameras"]) for v in self.sequences.values()}
        if len(counts) != 1:
            raise DataFormatError(self.root / MANIFEST, f"sequences with different camera counts {sorted(counts)}")
        return counts.pop()

    @property
    def sequences(self) -> dict[str, dict]:
        return self.manifest["sequences"]

    def shard_paths(self) -> list[Path]:
        return [self.root / s["name"] for s in self.manifest["shards"]]

    def clips_of(self, sequences: list[str]) -> list[ClipEntry]:
        """Clips of the given sequences, sorted by key; a sequence not in the set is an error."""
        missing = [s for s in sequences if s not in self.sequences]
        if missing:
            raise DataFormatError(
                self.root / MANIFEST,
                f"sequence(s) {', '.join(missing)} not in this shard set (it has {', '.join(sorted(self.sequences))})",
            )
        wanted = set(sequences)
        return sorted((c for c in self.clips if c.sequence in wanted), key=lambda c: c.key)

    def read_clip(self, entry: ClipEntry, start: int = 0, stop: int | None = None) -> RawClip:
        """Frames ``start .. stop-1`` (clip positions) of a clip: one seek, one contiguous read."""
        stop = entry.num_frames if stop is None else stop
        if not 0 <= start < stop <= entry.num_frames:
            raise ValueError(f"frames {start}..{stop - 1} are not in clip {entry.key} of {entry.num_frames} frames")
        info = self.sequences[entry.sequence]
        labeled = bool(info["labeled"])
        exts = tuple(c["image_ext"] for c in info["cameras"])
        names = [s for p in range(start, stop) for s in frame_suffixes(p, labeled, exts)]
        crcs = entry.crc32 or (None,) * len(entry.members)
        table = {s: (o, n, c) for (s, o, n), c in zip(entry.members, crcs)}
        path = self.root / entry.shard
        missing = [s for s in names if s not in table]
        if missing:
            raise DataFormatError(path, f"member {entry.key}.{missing[0]} is not in the manifest")
        lo = table[names[0]][0] - BLOCK
        hi = table[names[-1]][0] + table[names[-1]][1]
        blob = self._read_bytes(entry.shard, lo, hi - lo)
        data = {s: _member(blob, lo, path, entry.key, s, *table[s]) for s in names}
        where = f"{path}:{entry.key}"
        scans = [kitti.decode_velodyne(data[f"{p:03d}.bin"], f"{where}.{p:03d}.bin") for p in range(start, stop)]
        images = [
            [
                self._image(data[image_suffix(p, k, e)], info["cameras"][k], f"{where}.{image_suffix(p, k, e)}")
                for k, e in enumerate(exts)
            ]
            for p in range(start, stop)
        ]
        rel = None
        if labeled:
            rel = (
                np.stack(
                    [
                        decode_pose(data[f"{p:03d}.pose.npy"], f"{where}.{p:03d}.pose.npy")
                        for p in range(start + 1, stop)
                    ]
                )
                if stop - start > 1
                else np.zeros((0, 4, 4))
            )
        idx = np.arange(entry.first_frame + start, entry.first_frame + stop, dtype=np.int64)
        l2i = np.stack([c.lidar_to_image for c in self.cameras(entry.sequence)])
        return RawClip(entry.key, entry.sequence, idx, scans, images, rel, l2i, np.asarray(info["Tr"], np.float64))

    @staticmethod
    def _image(raw: bytes, camera: dict, where: str) -> np.ndarray:
        image = kitti.decode_image(raw, where)
        check_image_size(image, camera, where)
        return image

    def sequence_clips(self, sequence: str) -> list[ClipEntry]:
        """The chunks of a sequence shard set in frame order (checked to chain without gaps)."""
        chunks = self._by_sequence.get(sequence, [])
        if not chunks:
            frames = self.sequences[sequence]["num_frames"]
            raise DataFormatError(
                self.root / MANIFEST,
                f"sequence {sequence}: {frames} frame(s) and no chunk: too short to pair, nothing to read "
                f"(shard sets written now leave such sequences out; drop it from the sequences asked for)",
            )
        expect = 0
        for c in chunks:
            if c.first_frame != expect:
                raise DataFormatError(
                    self.root / MANIFEST,
                    self._not_whole(sequence)
                    or f"sequence {sequence}: chunk {c.key} starts at frame {c.first_frame}, expected {expect}",
                )
            expect = c.first_frame + c.num_pairs
        frames = self.sequences[sequence]["num_frames"]
        if chunks and expect != frames - 1:
            raise DataFormatError(
                self.root / MANIFEST,
                self._not_whole(sequence)
                or f"sequence {sequence}: chunks end at frame {expect}, the sequence has {frames} frames",
            )
        return chunks

    def _not_whole(self, sequence: str) -> str | None:
        """The message for reading a clip shard set as whole sequences (None for a sequences set)."""
        if self.manifest.get("kind") != "clips":
            return None
        return (
            f"these are clip shards (training clips of {self.clip_len} pairs, `dvlo4d shards --kind clips`), "
            f"which do not hold sequence {sequence} whole; evaluation and validation read whole sequences: "
            f"write them with `dvlo4d shards --kitti-root DATA --sequences {sequence} --out OUT "
            f"--kind sequences` and pass that folder"
        )

    def read_frames(self, sequence: str, first: int, last: int) -> RawClip:
        """Frames ``first .. last`` (inclusive) of a ``sequences`` shard set, across chunks."""
        parts = []
        for c in self.sequence_clips(sequence):
            lo, hi = max(first, c.first_frame), min(last, c.first_frame + c.num_pairs)
            if lo <= hi:
                parts.append(self.read_clip(c, lo - c.first_frame, hi - c.first_frame + 1))
        if not parts:
            raise ValueError(f"frames {first}..{last} are not in sequence {sequence}")
        return _concat(parts, f"{sequence}_{first:06d}")


def _concat(parts: list[RawClip], key: str) -> RawClip:
    """Join consecutive stretches of one sequence (a part may repeat the previous part's last frame)."""
    out = parts[0]
    for p in parts[1:]:
        skip = 1 if p.frame_index[0] == out.frame_index[-1] else 0
        rel = None if out.rel_poses is None else np.concatenate([out.rel_poses, p.rel_poses])
        out = RawClip(
            out.key,
            out.sequence,
            np.concatenate([out.frame_index, p.frame_index[skip:]]),
            out.scans + p.scans[skip:],
            out.images + p.images[skip:],
            rel,
            out.lidar_to_image,
            out.Tr,
        )
    return RawClip(key, out.sequence, out.frame_index, out.scans, out.images, out.rel_poses, out.lidar_to_image, out.Tr)


def _read_range(path: Path, offset: int, size: int) -> bytes:
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read(size)
    except OSError as exc:
        raise DataFormatError(path, f"cannot read ({exc.strerror})") from None


def _member(
    blob: bytes, base: int, path: Path, key: str, suffix: str, offset: int, size: int, crc: int | None = None
) -> bytes:
    """The data of one member, after checking its tar header names it and has its size, and its
    CRC-32 (when the manifest has one)."""
    head = blob[offset - BLOCK - base : offset - base]
    data = blob[offset - base : offset - base + size]
    where = f"{path}:{key}.{suffix}"
    if len(head) < BLOCK or len(data) < size:
        raise DataFormatError(where, f"truncated member ({len(data)} of {size} bytes)")
    try:
        info = tarfile.TarInfo.frombuf(head, "utf-8", "surrogateescape")
    except tarfile.HeaderError as exc:
        raise DataFormatError(where, f"bad tar header ({exc})") from None
    if info.name != f"{key}.{suffix}" or info.size != size:
        raise DataFormatError(where, f"tar header says {info.name!r} of {info.size} bytes: manifest mismatch")
    if crc is not None and zlib.crc32(data) != crc:
        raise DataFormatError(
            where, f"CRC-32 {zlib.crc32(data):08x} differs from the manifest's {crc:08x}: corrupt member"
        )
    return data


def iter_clip_keys(root: str | os.PathLike) -> Iterator[str]:
    """Keys of the samples in the shards, in tar order, by reading the tar headers (a check that
    the shards and the manifest agree, independent of the offsets)."""
    for path in ShardSet(root).shard_paths():
        with tarfile.open(path, "r") as tar:
            last = None
            for member in tar:
                key = member.name.split(".", 1)[0]
                if key != last:
                    yield key
                    last = key
