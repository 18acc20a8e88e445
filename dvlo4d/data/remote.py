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

:class:`RemoteShardSet` is a :class:`ShardSet` whose bytes come through a :class:`ShardReader`:
one forward-only connection at a time (HTTP ``Range`` requests start at the first byte needed;
a ``pipe:`` command is read from the shard's start and the bytes before are dropped), so reads
in stream order cost one request per run of clips. Failures are of two kinds:

* a transfer that breaks after bytes arrived (the connection drops, or stalls longer than
  ``timeout_s``) while the server answers: it is reopened where it stopped, at most ``retries``
  times per shard; then the rest of that shard is skipped like a damaged file (every later read
  of it raises a :class:`DataFormatError`, which the loaders skip and count as corrupt);
* a server that cannot be reached (connection refused or timed out, DNS, HTTP 5xx, a ``pipe:``
  command that fails before its first byte): an outage. It is retried with capped exponential
  backoff (0.1 s doubling, at most :data:`BACKOFF_CAP_S`) for ``retry_window_s`` seconds (and at
  least ``retries`` times); after that the read raises :class:`RemoteUnavailableError`, a network
  failure that the streaming loader counts apart from corrupt clips and that stops a training
  run with ``last.ckpt`` saved and exit status 75 (docs/FAULT_TOLERANCE.md). Until a read
  succeeds again, later reads try once each instead of waiting another window.

HTTP 403/404/410 mean the file is not there: the shard is skipped at once (a data problem). At
set-up, the manifest and every HTTP shard are checked (``HEAD``: exists, has the manifest's size)
with the same outage retries, so a 404 or an unreachable host is an error naming the URL.
"""
from __future__ import annotations

import bisect
import http.client
import json
import os
import select
import shlex
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TypeVar

from dvlo4d.data.shards import MANIFEST, ShardSet
from dvlo4d.errors import ConfigError, DataFormatError, RemoteUnavailableError

SCHEMES = ("http://", "https://", "pipe:")
BACKOFF_CAP_S = 10.0  # the longest wait between two tries of an unreachable server
T = TypeVar("T")
_CHUNK = 1 << 20  # bytes per socket / pipe read
_SKIP_READ_MAX = 4 << 20  # an HTTP gap up to this size is read through; a longer one is a new request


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
        (manifest names are plain file names already, dvlo4d/data/shards.py; a name that is not
        stays one word and never becomes shell syntax)."""
        return f"{self.head}{shlex.quote(name) if self.is_pipe else name}{self.tail}"

    @property
    def is_pipe(self) -> bool:
        return self.head.startswith("pipe:")


def parse_spec(text: str) -> RemoteSpec:
    """Split a remote source spec into its location and (for a pattern) its shard names."""
    text = str(text)
    if text.startswith("pipe:"):
        words = text[len("pipe:"):].split(" ")
        hits = [i for i, w in enumerate(words) if "/" in w and (w.endswith("/") or w.endswith(".tar"))]
        if len(hits) != 1:
            raise ConfigError(f"{text}: a pipe: source needs exactly one word naming the shards, ending in "
                              f"'.tar' (a brace pattern) or '/' (the folder of the shards and manifest.json)")
        i = hits[0]
        folder, _, last = words[i].rpartition("/")
        head = "pipe:" + " ".join(words[:i] + [folder + "/"])
        rest = " ".join(words[i + 1:]).strip()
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


# ----------------------------------------------------------------------------- connections


class _Connection:
    """One open byte stream of a shard from ``offset``: an HTTP response or a ``pipe:`` process."""

    def __init__(self, url: str, offset: int, end: int, timeout_s: float):
        self.url, self.timeout_s = url, timeout_s
        self.received = 0  # bytes read on this connection (0: the server never answered with data)
        self._resp: http.client.HTTPResponse | None = None
        self._pipe = None
        if url.startswith("pipe:"):
            from webdataset.gopen import gopen

            self._pipe = gopen(url, "rb", bufsize=0)  # unbuffered: select() sees every byte
            try:
                self.drop(offset)
            except BaseException:
                self.close()
                raise
            return
        headers = {"Range": f"bytes={offset}-{end - 1}"} if end > 0 else {}  # end 0: the whole file
        self._resp = urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout_s)
        if offset > 0 and self._resp.status != 206:  # the server ignored Range: read up to offset
            self.drop(offset)

    def read(self, n: int) -> bytes:
        """1..n bytes; ``ConnectionError`` when the stream ends, ``TimeoutError`` when it stalls."""
        if self._pipe is not None:
            fd = self._pipe.stream.fileno()
            if not select.select([fd], [], [], self.timeout_s)[0]:
                raise TimeoutError(f"no data for {self.timeout_s:g} s")
            data = os.read(fd, n)
            if not data:
                status = self._pipe.proc.poll()
                raise ConnectionError(f"the command ended (exit status {status})")
        else:
            data = self._resp.read1(n)
            if not data:
                raise ConnectionError("the server closed the connection")
        self.received += len(data)
        return data

    def drop(self, n: int) -> None:
        """Read and discard ``n`` bytes."""
        while n > 0:
            n -= len(self.read(min(n, _CHUNK)))

    def close(self) -> None:
        if self._resp is not None:
            self._resp.close()
        if self._pipe is not None:  # the command may still be writing: stop it, do not wait for it
            self._pipe.proc.kill()
            self._pipe.stream.close()
            self._pipe.proc.wait(self.timeout_s)


_NETWORK_ERRORS = (OSError, http.client.HTTPException)  # URLError, timeouts and ConnectionError are OSErrors
_MISSING = (403, 404, 410)  # HTTP statuses that say the file is not there (not an outage)


def _missing(exc: BaseException) -> bool:
    return isinstance(exc, urllib.error.HTTPError) and exc.code in _MISSING


def _unreachable(exc: BaseException) -> bool:
    """Whether a failure before the first byte says the server is unreachable (an outage):
    anything but an HTTP 4xx answer."""
    return not (isinstance(exc, urllib.error.HTTPError) and exc.code < 500)


class Outage:
    """Tries of an unreachable server: capped exponential backoff (0.1 s doubling, at most
    :data:`BACKOFF_CAP_S`) for ``window_s`` seconds from the first failure and at least
    ``retries`` retries. After a window ran out the server counts as offline: until a try
    succeeds, the next failure gives up at once (one try per read, not one window each)."""

    def __init__(self, retries: int, window_s: float):
        self.retries, self.window_s = int(retries), float(window_s)
        self.since: float | None = None
        self.tries = 0
        self.offline = False
        self.clock = time.monotonic  # seconds; replaceable (tests)

    def failed(self) -> float | None:
        """Count one failed try: the seconds to wait before the next one, or None: give up."""
        now = self.clock()
        self.since = now if self.since is None else self.since
        self.tries += 1
        waited = now - self.since
        if self.offline or (waited >= self.window_s and self.tries > self.retries):
            self.offline = True
            return None
        delay = min(0.1 * 2 ** (self.tries - 1), BACKOFF_CAP_S)
        return min(delay, self.window_s - waited) if waited < self.window_s else delay

    def succeeded(self) -> None:
        self.since, self.tries, self.offline = None, 0, False

    def describe(self) -> str:
        waited = 0.0 if self.since is None else self.clock() - self.since
        return (f"unreachable for {waited:.1f} s over {self.tries} tries, "
                f"data.remote_retry_window_s={self.window_s:g}")


class ShardReader:
    """Byte ranges of the shards of a remote set, read forward over one connection at a time.

    ``sizes``: shard name -> size in bytes (the manifest). Reads at increasing offsets of one
    shard continue on the open connection; anything else opens a new one. See the module
    docstring for retries, outages and skipped shard rests."""

    def __init__(self, spec: RemoteSpec, sizes: dict[str, int], retries: int, timeout_s: float,
                 retry_window_s: float = 0.0):
        self.spec, self.sizes = spec, sizes
        self.retries, self.timeout_s = int(retries), float(timeout_s)
        self.outage = Outage(self.retries, retry_window_s)
        self.failures: dict[str, int] = {}  # broken transfers, per shard
        self.dead: set[str] = set()  # shards whose rest is skipped
        self._conn: _Connection | None = None
        self._shard, self._pos, self._end = "", 0, 0

    def read(self, shard: str, offset: int, size: int, until: int | None = None) -> bytes:
        """``size`` bytes of ``shard`` from ``offset``; ``until``: this caller will read on up to
        that byte (the end of the range to request), default the end of the shard."""
        url = self.spec.url(shard)
        if shard in self.dead:
            raise DataFormatError(url, "skipped: the connection to this shard failed "
                                       f"{self.failures[shard]} time(s) earlier")
        end = max(offset + size, until if until is not None else self.sizes[shard])
        gap = offset - self._pos
        keep = (self._conn is not None and shard == self._shard and 0 <= gap and offset + size <= self._end
                and (self.spec.is_pipe or gap <= _SKIP_READ_MAX))
        if not keep:
            self.close()
            self._shard, self._pos, self._end = shard, offset, end
        out = bytearray()
        while len(out) < size or self._pos < offset:
            try:
                if self._conn is None:
                    self._conn = _Connection(url, self._pos, self._end, self.timeout_s)
                if self._pos < offset:
                    self._conn.drop(offset - self._pos)
                    self._pos = offset
                    continue
                data = self._conn.read(min(size - len(out), _CHUNK))
            except _NETWORK_ERRORS as exc:
                self._lost(url, shard, exc, self._conn.received if self._conn is not None else 0)
                continue
            self.outage.succeeded()
            out += data
            self._pos += len(data)
        return bytes(out)

    def _lost(self, url: str, shard: str, exc: BaseException, received: int) -> None:
        """A connection failed at ``self._pos`` after ``received`` bytes: wait and retry from
        there, or give the shard up (module docstring)."""
        self.close()
        if received == 0 and not _missing(exc) and _unreachable(exc):
            delay = self.outage.failed()
            if delay is None:
                raise RemoteUnavailableError(url, f"network failure at byte {self._pos}: the server cannot be reached "
                                                  f"({_reason(exc)}; {self.outage.describe()})") from None
            time.sleep(delay)
            return
        self.failures[shard] = self.retries + 1 if _missing(exc) else self.failures.get(shard, 0) + 1
        n = self.failures[shard]
        if n > self.retries:
            self.dead.add(shard)
            raise DataFormatError(url, f"connection lost at byte {self._pos} ({_reason(exc)}), {n - 1} "
                                       f"retry(ies) failed; the rest of the shard is skipped") from None
        time.sleep(min(0.1 * 2 ** (n - 1), 2.0))

    def close(self) -> None:
        if self._conn is not None:
            conn, self._conn = self._conn, None
            try:
                conn.close()
            except Exception:  # a broken connection may fail to close; it is gone anyway
                pass


def _reason(exc: BaseException) -> str:
    if isinstance(exc, urllib.error.HTTPError):
        return f"HTTP {exc.code} {exc.reason}"
    if isinstance(exc, urllib.error.URLError):
        return f"cannot reach the server: {exc.reason}"
    if isinstance(exc, TimeoutError):  # socket.timeout is TimeoutError
        return f"timed out: {exc}"
    return f"{type(exc).__name__}: {exc}"


def _patiently(url: str, attempt: Callable[[], T], outage: Outage, problem: str) -> T:
    """``attempt()``, retried while the server is unreachable (``outage``); a failure names
    ``url`` and ``problem``: a :class:`RemoteUnavailableError` once the outage gives up, a
    :class:`DataFormatError` for an answer that says the file is not there."""
    while True:
        try:
            result = attempt()
        except _NETWORK_ERRORS as exc:
            if _missing(exc) or not _unreachable(exc):
                raise DataFormatError(url, f"{problem} ({_reason(exc)})") from None
            delay = outage.failed()
            if delay is None:
                raise RemoteUnavailableError(url, f"{problem} ({_reason(exc)}; {outage.describe()})") from None
            time.sleep(delay)
            continue
        outage.succeeded()
        return result


def fetch_text(url: str, timeout_s: float, outage: Outage | None = None) -> str:
    """A small file (the manifest) through the same openers, retried through an ``outage``
    (default: no waiting); a clear error naming ``url``."""
    return _patiently(url, lambda: _read_all(url, timeout_s), outage or Outage(0, 0.0), "cannot read")


def _read_all(url: str, timeout_s: float) -> str:
    conn = _Connection(url, 0, 0, timeout_s)
    chunks = []
    try:
        while True:
            chunks.append(conn.read(_CHUNK))
    except ConnectionError as exc:  # the end of the stream (a pipe: also when the command failed)
        if url.startswith("pipe:") and conn._pipe.proc.wait(timeout_s) != 0:
            raise ConnectionError(str(exc)) from None
    finally:
        conn.close()
    return b"".join(chunks).decode()


def _head(url: str, timeout_s: float, outage: Outage) -> int | None:
    """The size the server reports for ``url`` (None if it sends no Content-Length)."""
    return _patiently(url, lambda: _head_once(url, timeout_s), outage,
                      "shard listed in the manifest cannot be read")


def _head_once(url: str, timeout_s: float) -> int | None:
    req = urllib.request.Request(url, method="HEAD")
    with urllib.request.urlopen(req, timeout=timeout_s) as resp:
        length = resp.headers.get("Content-Length")
    return int(length) if length is not None else None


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

    def __init__(self, spec: str, retries: int = 3, timeout_s: float = 30.0, retry_window_s: float = 0.0):
        self.spec = parse_spec(spec)
        self.root = RemoteRoot(self.spec)  # type: ignore[assignment]
        self.retries, self.timeout_s, self.retry_window_s = int(retries), float(timeout_s), float(retry_window_s)
        if self.retries < 0 or not self.timeout_s > 0 or self.retry_window_s < 0:
            raise ConfigError(f"data.remote_retries and data.remote_retry_window_s must be >= 0 and "
                              f"data.remote_timeout_s > 0, got {retries}, {retry_window_s}, {timeout_s}")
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
            raise DataFormatError(url, f"the pattern {self.spec.text} names {unknown[0]}, which the manifest "
                                       f"does not list ({len(unknown)} such)")
        keep = set(self.spec.names)
        manifest["shards"] = [s for s in manifest["shards"] if s["name"] in keep]
        manifest["clips"] = [c for c in manifest["clips"] if c["shard"] in keep]
        return json.dumps(manifest)

    def _check_shard_files(self, shards: dict[str, dict]) -> None:
        if self.spec.is_pipe:  # a command cannot be asked cheaply; failures show when streaming
            return
        for name, record in shards.items():
            size = _head(self.spec.url(name), self.timeout_s, self._setup_outage)
            if size is not None and "bytes" in record and size != int(record["bytes"]):
                raise DataFormatError(self.spec.url(name), f"the server has {size} bytes, the manifest says "
                                                           f"{record['bytes']}")

    @property
    def sizes(self) -> dict[str, int]:
        return {s["name"]: int(s["bytes"]) for s in self.manifest["shards"]}

    @property
    def reader(self) -> ShardReader:
        """This process's reader (made on first use, so that every loader worker has its own)."""
        if self._reader is None:
            self._reader = ShardReader(self.spec, self.sizes, self.retries, self.timeout_s, self.retry_window_s)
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
                return blob[offset - base:offset - base + size]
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
        return blob[offset - base:offset - base + size]


def open_shard_set(spec: Any, cfg: Any = None) -> ShardSet:
    """The shard set of a source spec: a local directory or a remote set (``cfg``: the data
    config, for ``remote_retries`` / ``remote_timeout_s`` / ``remote_retry_window_s``)."""
    if not is_remote(spec):
        return ShardSet(Path(spec))
    return RemoteShardSet(str(spec), int(getattr(cfg, "remote_retries", 3)),
                          float(getattr(cfg, "remote_timeout_s", 30.0)),
                          float(getattr(cfg, "remote_retry_window_s", 300.0)))
