"""Bytes of files at a URL (``http(s)://``) or behind a webdataset ``pipe:`` command, read the way
a remote shard set (:mod:`dvlo4d.data.remote`) needs them: :class:`ShardReader` keeps one
forward-only connection at a time (HTTP ``Range`` requests start at the first byte needed; a
``pipe:`` command is read from the shard's start and the bytes before are dropped), so reads in
stream order cost one request per run of clips. Failures are of two kinds:

* a transfer that breaks after bytes arrived (the connection drops, stalls longer than
  ``timeout_s``, or trickles slower than ``min_bytes_per_s`` over a ``timeout_s`` window) while
  the server answers: it is reopened where it stopped, at most ``retries``
  times per shard; then the rest of that shard is skipped like a damaged file (every later read
  of it raises a :class:`DataFormatError`, which the loaders skip and count as corrupt);
* a server that cannot be reached (connection refused or timed out, DNS, HTTP 5xx, a ``pipe:``
  command that fails before its first byte): an outage (:class:`Outage`). It is retried with
  capped exponential backoff (0.1 s doubling, at most :data:`BACKOFF_CAP_S`) for
  ``retry_window_s`` seconds (and at least ``retries`` times); after that the read raises
  :class:`RemoteUnavailableError`, a network failure that the streaming loader counts apart from
  corrupt clips and that stops a training run with ``last.ckpt`` saved and exit status 75
  (docs/FAULT_TOLERANCE.md). Until a read succeeds again, later reads try once each instead of
  waiting another window.

HTTP 403/404/410 mean the file is not there: the shard is skipped at once (a data problem). The
small reads of a set's set-up (:func:`fetch_text` of the manifest, :func:`head_size` of every HTTP
shard) take the same outage retries, so a 404 or an unreachable host is an error naming the URL.
"""

from __future__ import annotations

import http.client
import os
import select
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import TypeVar

from dvlo4d.errors import DataFormatError, RemoteUnavailableError

BACKOFF_CAP_S = 10.0  # the longest wait between two tries of an unreachable server
T = TypeVar("T")
_CHUNK = 1 << 20  # bytes per socket / pipe read
_SKIP_READ_MAX = 4 << 20  # an HTTP gap up to this size is read through; a longer one is a new request


# ----------------------------------------------------------------------------- connections


class _Connection:
    """One open byte stream of a shard from ``offset``: an HTTP response or a ``pipe:`` process."""

    def __init__(self, url: str, offset: int, end: int, timeout_s: float, min_bytes_per_s: float = 0.0):
        self.url, self.timeout_s, self.min_bytes_per_s = url, timeout_s, min_bytes_per_s
        self.received = 0  # bytes read on this connection (0: the server never answered with data)
        # seconds spent waiting inside read() (not between reads: the consumer may compute for
        # minutes before it reads on), and the (seconds, bytes) at the start of the rate window
        self._waited = 0.0
        self._window = (0.0, 0)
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
        """1..n bytes; ``ConnectionError`` when the stream ends, ``TimeoutError`` when it stalls
        or trickles (:meth:`_check_rate`)."""
        start = time.monotonic()
        try:
            data = self._read(n)
        finally:
            self._waited += time.monotonic() - start
        self.received += len(data)
        self._check_rate()
        return data

    def _read(self, n: int) -> bytes:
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
        return data

    def _check_rate(self) -> None:
        """``TimeoutError`` when the bytes of the last ``timeout_s`` window of waiting came slower
        than ``min_bytes_per_s``: a trickling server (each byte inside the stall timeout) would
        otherwise hold a batch for as long as it pleases."""
        if self.min_bytes_per_s <= 0:
            return
        start, base = self._window
        elapsed = self._waited - start
        if elapsed < self.timeout_s:
            return
        rate = (self.received - base) / elapsed
        if rate < self.min_bytes_per_s:
            raise TimeoutError(
                f"{rate:.0f} bytes/s over {elapsed:.1f} s, below data.remote_min_bytes_per_s={self.min_bytes_per_s:g}"
            )
        self._window = (self._waited, self.received)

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


# ----------------------------------------------------------------------------- failures and outages


_NETWORK_ERRORS = (OSError, http.client.HTTPException)  # URLError, timeouts and ConnectionError are OSErrors
_MISSING = (403, 404, 410)  # HTTP statuses that say the file is not there (not an outage)


def _missing(exc: BaseException) -> bool:
    return isinstance(exc, urllib.error.HTTPError) and exc.code in _MISSING


def _unreachable(exc: BaseException) -> bool:
    """Whether a failure before the first byte says the server is unreachable (an outage):
    anything but an HTTP 4xx answer."""
    return not (isinstance(exc, urllib.error.HTTPError) and exc.code < 500)


def _reason(exc: BaseException) -> str:
    if isinstance(exc, urllib.error.HTTPError):
        return f"HTTP {exc.code} {exc.reason}"
    if isinstance(exc, urllib.error.URLError):
        return f"cannot reach the server: {exc.reason}"
    if isinstance(exc, TimeoutError):  # socket.timeout is TimeoutError
        return f"timed out: {exc}"
    return f"{type(exc).__name__}: {exc}"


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
        return f"unreachable for {waited:.1f} s over {self.tries} tries, data.remote_retry_window_s={self.window_s:g}"


# ----------------------------------------------------------------------------- reads


class ShardReader:
    """Byte ranges of the shards of a remote set, read forward over one connection at a time.

    ``url(name)``: the URL (or ``pipe:`` command) of shard ``name``; ``sizes``: shard name -> size
    in bytes (the manifest). Reads at increasing offsets of one shard continue on the open
    connection; anything else opens a new one. See the module docstring for retries, outages and
    skipped shard rests."""

    def __init__(
        self,
        url: Callable[[str], str],
        sizes: dict[str, int],
        retries: int,
        timeout_s: float,
        retry_window_s: float = 0.0,
        min_bytes_per_s: float = 0.0,
    ):
        self.url, self.sizes = url, sizes
        self.min_bytes_per_s = float(min_bytes_per_s)
        self.retries, self.timeout_s = int(retries), float(timeout_s)
        self.outage = Outage(self.retries, retry_window_s)
        self.failures: dict[str, int] = {}  # broken transfers, per shard
        self.dead: set[str] = set()  # shards whose rest is skipped
        self._conn: _Connection | None = None
        self._shard, self._pos, self._end = "", 0, 0

    def read(self, shard: str, offset: int, size: int, until: int | None = None) -> bytes:
        """``size`` bytes of ``shard`` from ``offset``; ``until``: this caller will read on up to
        that byte (the end of the range to request), default the end of the shard."""
        url = self.url(shard)
        if shard in self.dead:
            raise DataFormatError(
                url, f"skipped: the connection to this shard failed {self.failures[shard]} time(s) earlier"
            )
        end = max(offset + size, until if until is not None else self.sizes[shard])
        gap = offset - self._pos
        keep = (
            self._conn is not None
            and shard == self._shard
            and 0 <= gap
            and offset + size <= self._end
            and (url.startswith("pipe:") or gap <= _SKIP_READ_MAX)
        )
        if not keep:
            self.close()
            self._shard, self._pos, self._end = shard, offset, end
        out = bytearray()
        while len(out) < size or self._pos < offset:
            try:
                if self._conn is None:
                    self._conn = _Connection(url, self._pos, self._end, self.timeout_s, self.min_bytes_per_s)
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
                raise RemoteUnavailableError(
                    url,
                    f"network failure at byte {self._pos}: the server cannot be reached "
                    f"({_reason(exc)}; {self.outage.describe()})",
                ) from None
            time.sleep(delay)
            return
        self.failures[shard] = self.retries + 1 if _missing(exc) else self.failures.get(shard, 0) + 1
        n = self.failures[shard]
        if n > self.retries:
            self.dead.add(shard)
            raise DataFormatError(
                url,
                f"connection lost at byte {self._pos} ({_reason(exc)}), {n - 1} "
                f"retry(ies) failed; the rest of the shard is skipped",
            ) from None
        time.sleep(min(0.1 * 2 ** (n - 1), 2.0))

    def close(self) -> None:
        if self._conn is not None:
            conn, self._conn = self._conn, None
            try:
                conn.close()
            except Exception:  # a broken connection may fail to close; it is gone anyway
                pass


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


def head_size(url: str, timeout_s: float, outage: Outage) -> int | None:
    """The size the server reports for ``url`` (None if it sends no Content-Length)."""
    return _patiently(url, lambda: _head_once(url, timeout_s), outage, "shard listed in the manifest cannot be read")


def _head_once(url: str, timeout_s: float) -> int | None:
    req = urllib.request.Request(url, method="HEAD")
    with urllib.request.urlopen(req, timeout=timeout_s) as resp:
        length = resp.headers.get("Content-Length")
    return int(length) if length is not None else None
