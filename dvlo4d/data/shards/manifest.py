"""The integrity checks of an untrusted ``manifest.json`` (:mod:`.format`): its format and
version, every field of its JSON type, shard names plain file names, sequence ids plain ids, and
every clip naming a listed shard and sequence, so that no entry reaches outside the set's folder
(or into a ``pipe:`` command). A failed check is a :class:`DataFormatError` naming the manifest
and the field (e.g. ``clips[3].offset``)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import NoReturn

import numpy as np

from dvlo4d.data.shards.format import FORMAT, READABLE_VERSIONS, ClipEntry, is_sequence_id, shard_name_problem
from dvlo4d.errors import DataFormatError

_JSON_KINDS: dict[str, type | tuple[type, ...]] = {
    "an object": dict,
    "a list": list,
    "a string": str,
    "an integer": int,
    "a boolean": bool,
    "a number": (int, float),
}


def _is(value: object, kind: str) -> bool:
    """Whether a JSON value is of ``kind`` (a key of :data:`_JSON_KINDS`; true/false are no numbers)."""
    if kind in ("an integer", "a number") and isinstance(value, bool):
        return False
    return isinstance(value, _JSON_KINDS[kind])


def parse_manifest(text: str, path: str | os.PathLike) -> dict:
    """The manifest ``text`` read from ``path``, parsed and type-checked; a version-1 manifest
    (one camera, ``P2`` and ``Tr``) gets its ``cameras`` record (``P2 @ Tr``)."""
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataFormatError(path, f"not valid JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise DataFormatError(path, f"the manifest must be a JSON object, got {type(manifest).__name__}")
    fmt, version = manifest.get("format"), manifest.get("format_version")
    if fmt != FORMAT or not _is(version, "an integer") or version not in READABLE_VERSIONS:
        raise DataFormatError(
            path, f"not a {FORMAT} manifest of version {READABLE_VERSIONS} (format {fmt!r} v{version})"
        )
    _ManifestCheck(path).manifest(manifest, version)
    if version == 1:  # single camera: image_2 with P2 @ Tr
        for info in manifest["sequences"].values():
            l2i = np.asarray(info["P2"], np.float64) @ np.asarray(info["Tr"], np.float64)
            info["cameras"] = [{"name": "image_2", "lidar_to_image": l2i.tolist(), "image_ext": "png"}]
    return manifest


def check_references(manifest: dict, clips: Sequence[ClipEntry], path: str | os.PathLike) -> None:
    """Every clip names a shard and a sequence the manifest lists, and every shard holds the
    number of clips its record says."""
    shards = {s["name"]: s for s in manifest["shards"]}
    counts: dict[str, int] = {}
    for c in clips:
        if c.shard not in shards:
            raise DataFormatError(path, f"clip {c.key} names shard {c.shard}, which the manifest does not list")
        if c.sequence not in manifest["sequences"]:
            raise DataFormatError(path, f"clip {c.key} belongs to unlisted sequence {c.sequence}")
        counts[c.shard] = counts.get(c.shard, 0) + 1
    for name, s in shards.items():
        if counts.get(name, 0) != s["num_clips"]:
            raise DataFormatError(
                path, f"shard {name}: manifest lists {counts.get(name, 0)} clips, says {s['num_clips']}"
            )


class _ManifestCheck:
    """Type checks of a parsed manifest: a wrong JSON type or a missing field is a
    :class:`DataFormatError` naming the manifest file and the field (e.g. ``clips[3].offset``)."""

    def __init__(self, path: str | os.PathLike):
        self.path = path

    def fail(self, where: str, problem: str) -> NoReturn:
        raise DataFormatError(self.path, f"{where}: {problem}")

    def value(self, value: object, kind: str, where: str) -> object:
        if not _is(value, kind):
            self.fail(where, f"must be {kind}, got {type(value).__name__} {json.dumps(value)[:60]}")
        return value

    def field(self, record: dict, key: str, kind: str, where: str, optional: bool = False) -> object:
        if key not in record:
            if not optional:
                self.fail(f"{where}.{key}" if where else key, "missing")
            return None
        return self.value(record[key], kind, f"{where}.{key}" if where else key)

    def matrix(self, record: dict, key: str, shape: tuple[int, int], where: str) -> None:
        rows = self.field(record, key, "a list", where)
        if len(rows) != shape[0] or not all(
            isinstance(r, list) and len(r) == shape[1] and all(_is(v, "a number") for v in r) for r in rows
        ):
            self.fail(f"{where}.{key}", f"must be a {shape[0]} x {shape[1]} list of numbers")

    def manifest(self, m: object, version: int) -> None:
        self.value(m, "an object", "the manifest")
        for key, kind in (
            ("kind", "a string"),
            ("clip_len", "an integer"),
            ("sequences", "an object"),
            ("shards", "a list"),
            ("clips", "a list"),
        ):
            self.field(m, key, kind, "")
        self.field(m, "created", "an object", "", optional=True)
        self.field(m, "notes", "a list", "", optional=True)
        for seq, info in m["sequences"].items():
            self.sequence(seq, info, version)
        for i, shard in enumerate(m["shards"]):
            self.shard(shard, f"shards[{i}]")
        for i, clip in enumerate(m["clips"]):
            self.clip(clip, f"clips[{i}]")

    def sequence(self, seq: str, info: object, version: int) -> None:
        where = f"sequences[{seq!r}]"
        if not is_sequence_id(seq):
            self.fail(where, "the sequence id must be letters, digits or '-' (it names output files)")
        self.value(info, "an object", where)
        self.field(info, "num_frames", "an integer", where)
        self.field(info, "labeled", "a boolean", where)
        self.matrix(info, "Tr", (4, 4), where)
        if version == 1:
            self.matrix(info, "P2", (3, 4), where)
            return
        for k, cam in enumerate(self.field(info, "cameras", "a list", where)):
            at = f"{where}.cameras[{k}]"
            self.value(cam, "an object", at)
            self.field(cam, "name", "a string", at)
            self.matrix(cam, "lidar_to_image", (3, 4), at)
            if self.field(cam, "image_ext", "a string", at) not in ("png", "jpg"):
                self.fail(f"{at}.image_ext", f"must be 'png' or 'jpg', got {cam['image_ext']!r}")
            size = self.field(cam, "image_size", "a list", at, optional=True)
            if size is not None and (len(size) != 2 or not all(_is(v, "an integer") for v in size)):
                self.fail(f"{at}.image_size", f"must be [height, width] integers, got {size}")

    def shard(self, shard: object, where: str) -> None:
        self.value(shard, "an object", where)
        problem = shard_name_problem(self.field(shard, "name", "a string", where))
        if problem:
            self.fail(f"{where}.name", f"{problem}: refused")
        self.field(shard, "num_clips", "an integer", where)
        self.field(shard, "bytes", "an integer", where, optional=True)

    def clip(self, clip: object, where: str) -> None:
        self.value(clip, "an object", where)
        for key in ("key", "shard", "sequence"):
            self.field(clip, key, "a string", where)
        for key in ("first_frame", "num_frames", "offset", "bytes"):
            if self.field(clip, key, "an integer", where) < 0:  # a byte range of a remote read
                self.fail(f"{where}.{key}", "must be >= 0")
        for j, member in enumerate(self.field(clip, "members", "a list", where)):
            if not (
                isinstance(member, list)
                and len(member) == 3
                and _is(member[0], "a string")
                and _is(member[1], "an integer")
                and _is(member[2], "an integer")
                and min(member[1], member[2]) >= 0
            ):
                self.fail(f"{where}.members[{j}]", f"must be [suffix, offset, size], got {json.dumps(member)[:60]}")
        crc = self.field(clip, "crc32", "a list", where, optional=True)
        if crc is not None and not all(_is(c, "an integer") for c in crc):
            self.fail(f"{where}.crc32", "must be a list of integers")
