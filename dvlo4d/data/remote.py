"""Clip shard sets reached by URL: ``http(s)://`` servers and webdataset's ``pipe:`` commands.

A source spec (``data.train_shards`` / ``val_shards`` / ``test_shards``) is one of

* a local directory: :class:`~dvlo4d.data.shards.ShardSet`, per-clip random access (unchanged);
* a URL prefix, ``https://host/kitti/train/``: every shard its ``manifest.json`` lists;
* a brace pattern, ``https://host/kitti/train/kitti_train-{000000..000041}.tar`` (webdataset's
  brace expansion): those shards only; the manifest is read from beside them;
* a webdataset ``pipe:`` command, ``pipe:aws s3 cp s3://bucket/train/x-{000000..000041}.tar -``
  or ``pipe:gsutil cat gs://bucket/train/``: the one word that ends in ``.tar`` (a pattern) or
  ``/`` (a prefix) is the location; the manifest is read by the same command with that word's
  file name replaced by ``manifest.json``.

:class:`RemoteShardSet` is a :class:`ShardSet` whose bytes come through a
:class:`~dvlo4d.data.remote_io.ShardReader` (one forward-only connection at a time; retries,
outages and skipped shards: :mod:`dvlo4d.data.remote_io`). At set-up, the manifest and every
HTTP shard are checked (``HEAD``: exists, has the manifest's size) with the same outage retries,
so a 404 or an unreachable host is an error naming the URL.
"""

from __future__ import annotations

import bisect
import json
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvlo4d.data.remote_io import Outage, ShardReader, fetch_text, head_size
from dvlo4d.data.shards import MANIFEST, ShardSet
from dvlo4d.errors import ConfigError, DataFormatError

SCHEMES = ("http://", "https://", "pipe:")


def is_remote(spec: Any) -> bool:
    """True for an ``http(s)://`` or ``pipe:`` source spec (else a local directory)."""
    return str(spec).startswith(SCHEMES)


# ----------------------------------------------------------------------------- source specs


@dataclass(frozen=True)
class RemoteSpec:
    """Where a remote shard set is: ``head + name + tail`` is the URL (or ``pipe:`` command) of
    the file ``name`` beside the shards; ``names`` the shards a brace pattern chose (None: all)."""

    text: str
    head: str
    tail: str
    names: tuple[str, ...] | None

    def url(self, name: str) -> str:
        """The location of file ``name``. In a ``pipe:`` command the name is shell-quoted as well
        (manifest names are plain file names already, :mod:`dvlo4d.data.shards.manifest`; a name
        that is not stays one word and never becomes shell syntax)."""
        return f"{self.head}{shlex.quote(name) if self.is_pipe else name}{self.tail}"

    @property
    def is_pipe(self) -> bool:
        return self.head.startswith("pipe:")


def parse_spec(text: str) -> RemoteSpec:
    """Split a remote source spec into its location and (for a pattern) its shard names."""
    text = str(text)
    if text.startswith("pipe:"):
        words = text[len("pipe:") :].split(" ")
        hits = [i for i, w in enumerate(words) if "/" in w and (w.endswith("/") or w.endswith(".tar"))]
        if len(hits) != 1:
            raise ConfigError(
                f"{text}: a pipe: source needs exactly one word naming the shards, ending in "
                f"'.tar' (a brace pattern) or '/' (the folder of the shards and manifest.json)"
            )
        i = hits[0]
        folder, _, last = words[i].rpartition("/")
        head = "pipe:" + " ".join(words[:i] + [folder + "/"])
        rest = " ".join(words[i + 1 :]).strip()
        return RemoteSpec(text, head, f" {rest}" if rest else "", _names(last, text))
    folder, _, last = text.rpartition("/")
    if last.endswith(".tar"):
        return RemoteSpec(text, folder + "/", "", _names(last, text))
    return RemoteSpec(text, text.rstrip("/") + "/", "", None)


def _names(last: str, text: str) -> tuple[str, ...] | None:
    """The shard file names of a pattern's last path component (webdataset's brace expansion)."""
    if not last:
        return None
    from webdataset.shardlists import expand_urls

    names = tuple(expand_urls(last))
    if any("/" in n for n in names):
        raise ConfigError(f"{text}: braces may only expand the shard file name")
    return names


# ----------------------------------------------------------------------------- the shard set


class RemoteRoot:
    """``ShardSet.root`` of a remote set: ``root / name`` is the URL of ``name``; prints as the spec."""

    def __init__(self, spec: RemoteSpec):
        self.spec = spec

    def __truediv__(self, name: str) -> str:
        return self.spec.url(name)

    def __fspath__(self) -> str:
        return self.spec.text

    __str__ = __fspath__


class RemoteShardSet(ShardSet):
    """A shard set at a URL or behind a ``pipe:`` command (see the module docstring); the same
    manifest checks and clip decoding as a local set, its bytes read by a :class:`ShardReader`."""

    def __init__(
        self,
        spec: str,
        retries: int = 3,
        timeout_s: float = 30.0,
        retry_window_s: float = 0.0,
        min_bytes_per_s: float = 0.0,
    ):
        self.spec = parse_spec(spec)
        self.min_bytes_per_s = float(min_bytes_per_s)
        self.root = RemoteRoot(self.spec)  # type: ignore[assignment]
        self.retries, self.timeout_s, self.retry_window_s = int(retries), float(timeout_s), float(retry_window_s)
        if self.retries < 0 or not self.timeout_s > 0 or self.retry_window_s < 0:
            raise ConfigError(
                f"data.remote_retries and data.remote_retry_window_s must be >= 0 and "
                f"data.remote_timeout_s > 0, got {retries}, {retry_window_s}, {timeout_s}"
            )
        self._setup_outage = Outage(self.retries, self.retry_window_s)
        self._reader: ShardReader | None = None
        self._held: tuple[str, int, bytes] | None = None
        self._recent: dict[tuple[str, int], bytes] = {}  # the last clips read whole (random access)
        self._index: dict[str, tuple[list[int], list[Any]]] | None = None  # shard -> clip offsets, clips
        url = self.spec.url(MANIFEST)
        self._load(self._selected(fetch_text(url, self.timeout_s, self._setup_outage), url), url)

    def _selected(self, text: str, url: str) -> str:
        """The manifest text, restricted to the shards of a brace pattern."""
        if self.spec.names is None:
            return text
        try:
            manifest = json.loads(text)
            listed = {s["name"] for s in manifest["shards"]}
        except (json.JSONDecodeError, KeyError, TypeError):
            return text  # _load names the problem
        unknown = [n for n in self.spec.names if n not in listed]
        if unknown:
            raise DataFormatError(
                url,
                f"the pattern {self.spec.text} names {unknown[0]}, which the manifest "
                f"does not list ({len(unknown)} such)",
            )
        keep = set(self.spec.names)
        manifest["shards"] = [s for s in manifest["shards"] if s["name"] in keep]
        manifest["clips"] = [c for c in manifest["clips"] if c["shard"] in keep]
        return json.dumps(manifest)

    def _check_shard_files(self, shards: dict[str, dict]) -> None:
        if self.spec.is_pipe:  # a command cannot be asked cheaply; failures show when streaming
            return
        for name, record in shards.items():
            size = head_size(self.spec.url(name), self.timeout_s, self._setup_outage)
            if size is not None and "bytes" in record and size != int(record["bytes"]):
                raise DataFormatError(
                    self.spec.url(name), f"the server has {size} bytes, the manifest says {record['bytes']}"
                )

    @property
    def sizes(self) -> dict[str, int]:
        return {s["name"]: int(s["bytes"]) for s in self.manifest["shards"]}

    @property
    def reader(self) -> ShardReader:
        """This process's reader (made on first use, so that every loader worker has its own)."""
        if self._reader is None:
            self._reader = ShardReader(
                self.spec.url, self.sizes, self.retries, self.timeout_s, self.retry_window_s, self.min_bytes_per_s
            )
        return self._reader

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_reader": None, "_held": None, "_recent": {}}

    def read_range(self, shard: str, offset: int, size: int, until: int | None = None) -> bytes:
        """Bytes of a shard through this process's reader (``until``: see :meth:`ShardReader.read`)."""
        return self.reader.read(shard, offset, size, until)

    def decode(self, entry, blob: bytes):
        """The :class:`RawClip` of ``entry`` from ``blob``, its bytes ``entry.offset ..
        entry.offset + entry.nbytes`` (the same member checks and decoders as a local read)."""
        self._held = (entry.shard, entry.offset, blob)
        try:
            return self.read_clip(entry)
        finally:
            self._held = None

    def _read_bytes(self, shard: str, offset: int, size: int) -> bytes:
        """A range of one clip: from the clip being decoded, else its whole clip is read (and
        kept among the last two), so that the overlapping reads of a sequence's chunks (their
        boundary frames) cost no second request."""
        if self._held is not None and self._held[0] == shard:
            base, blob = self._held[1], self._held[2]
            if base <= offset and offset + size <= base + len(blob):
                return blob[offset - base : offset - base + size]
        if self._index is None:
            self._index = {}
            for c in sorted(self.clips, key=lambda c: c.offset):
                starts, entries = self._index.setdefault(c.shard, ([], []))
                starts.append(c.offset)
                entries.append(c)
        starts, entries = self._index.get(shard, ([], []))
        k = bisect.bisect_right(starts, offset) - 1
        if k < 0 or offset + size > entries[k].offset + entries[k].nbytes:  # not inside one clip
            return self.read_range(shard, offset, size)
        base = entries[k].offset
        if (shard, base) not in self._recent:
            self._recent[(shard, base)] = self.read_range(shard, base, entries[k].nbytes)
            while len(self._recent) > 2:
                self._recent.pop(next(iter(self._recent)))
        blob = self._recent[(shard, base)]
        return blob[offset - base : offset - base + size]


def open_shard_set(spec: Any, cfg: Any = None) -> ShardSet:
    """The shard set of a source spec: a local directory or a remote set (``cfg``: the data
    config, for ``remote_retries`` / ``remote_timeout_s`` / ``remote_retry_window_s`` /
    ``remote_min_bytes_per_s``)."""
    if not is_remote(spec):
        return ShardSet(Path(spec))
    return RemoteShardSet(
        str(spec),
        int(getattr(cfg, "remote_retries", 3)),
        float(getattr(cfg, "remote_timeout_s", 30.0)),
        float(getattr(cfg, "remote_retry_window_s", 300.0)),
        float(getattr(cfg, "remote_min_bytes_per_s", 0.0)),
    )
