"""Training clips streamed from a remote shard set (:mod:`dvlo4d.data.remote`), shard by shard.

Locally every clip is one seek away, so :class:`~dvlo4d.data.datasets.TrainClipDataset`
shuffles clips exactly. A remote set is read front to back instead, and the epoch's order is:

1. the shards holding the training clips are permuted with ``(seed, epoch)``, the same
   permutation on every rank (shuffle BEFORE the split); their clips, in file order, form the
   epoch's stream of N clips;
2. every rank gets ``n = N // (B * world_size)`` batches, exactly as many as the local loader
   (so DDP never hangs and ``__len__`` is exact): rank r takes the contiguous stretch
   ``[r n B, (r + 1) n B)`` of the stream (a shard at a boundary is read partly by two ranks,
   each only its own byte range); the last ``N mod (B * world_size)`` clips sit out this epoch;
3. loader worker w of W (the main process when ``num_workers=0``: W = 1) makes the rank's
   batches ``w, w + W, ...`` (the DataLoader hands them out round-robin, so in order); it gets
   the next contiguous stretch of the rank's clips, as many as its batches hold;
4. a worker passes its clips through a seeded shuffle buffer of ``shuffle_buffer`` clips (the
   reservoir of webdataset's ``.shuffle``), seeded by ``(seed, epoch, rank, world_size, w, W)``.

The buffer never looks at the data, so the whole order is computed up front from the manifest
(:func:`stream_plan`): a pure function of ``(seed, epoch, rank, world_size, num_workers,
shuffle_buffer)``. That makes resume exact: a resumed worker knows which clips its remaining
batches need, opens its first request at the first byte of the first one, and never reads a
clip it has already handed out. At most ``shuffle_buffer`` clips (their encoded bytes) wait in a
worker's memory. A clip that cannot be read (corrupt member, a shard given up after
``remote_retries``) is skipped and counted like a local one; its slot is filled with a good clip
of the same batch (else the worker's previous good clip, else its next one).

A clip lost to a network failure (the server unreachable for ``data.remote_retry_window_s``:
:class:`~dvlo4d.errors.RemoteUnavailableError`) is not corrupt: its slot is filled the same way
but the batch lists it under ``network_lost_keys`` (with the error under ``network_error``)
instead of ``corrupt_keys``, and the training run stops at the end of that batch with
``last.ckpt`` saved (:class:`dvlo4d.training.callbacks.PreemptionHandler`). A worker whose
first batch has no clip to fill with raises the error instead.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from dvlo4d.data.clip_batch import ClipBatch, ReadReport
from dvlo4d.data.config import DataConfig
from dvlo4d.data.datasets import TrainClipDataset, worker_slot
from dvlo4d.data.remote import RemoteShardSet
from dvlo4d.data.shards import ClipEntry, RawClip
from dvlo4d.data.transforms import ClipTransform, collate
from dvlo4d.errors import ConfigError, DataFormatError, RemoteUnavailableError


def buffer_order(n: int, size: int, rng: np.random.Generator) -> list[int]:
    """The output order of a shuffle buffer of ``size`` items fed items ``0..n-1``: fill the
    buffer, then each new item replaces a uniformly drawn one, which is emitted; at the end the
    buffer drains in random order. ``size <= 1``: the input order."""
    if size <= 1:
        return list(range(n))
    buf, out = [], []
    for i in range(n):
        if len(buf) < size:
            buf.append(i)
            continue
        k = int(rng.integers(len(buf)))
        out.append(buf[k])
        buf[k] = i
    while buf:
        out.append(buf.pop(int(rng.integers(len(buf)))))
    return out


@dataclass(frozen=True)
class WorkerPlan:
    """One worker's epoch: ``block`` its clips in stream order, ``batches[k]`` the clip indices
    of the rank's batch ``worker + k * num_workers``."""

    worker: int
    block: list[int]
    batches: list[list[int]]


def stream_plan(
    clips: Sequence[ClipEntry],
    batch_size: int,
    seed: int,
    epoch: int,
    rank: int,
    world_size: int,
    num_workers: int,
    shuffle_buffer: int,
) -> list[WorkerPlan]:
    """Every worker's plan for ``rank`` in ``epoch`` (module docstring, steps 1-4); indices
    into ``clips``. A pure function of its arguments."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside world size {world_size}")
    by_shard: dict[str, list[int]] = {}
    for i, c in enumerate(clips):
        by_shard.setdefault(c.shard, []).append(i)
    names = sorted(by_shard)
    perm = np.random.default_rng([seed & 0xFFFFFFFF, epoch, 0x5A4D]).permutation(len(names))
    stream = [i for p in perm for i in sorted(by_shard[names[p]], key=lambda i: clips[i].offset)]
    n = len(clips) // (batch_size * world_size)
    mine = stream[rank * n * batch_size : (rank + 1) * n * batch_size]
    plans, start = [], 0
    for w in range(num_workers):
        count = len(range(w, n, num_workers))
        block = mine[start : start + count * batch_size]
        start += len(block)
        rng = np.random.default_rng([seed & 0xFFFFFFFF, epoch, rank, world_size, w, num_workers, 0xB0F])
        order = [block[k] for k in buffer_order(len(block), shuffle_buffer, rng)]
        plans.append(WorkerPlan(w, block, [order[k * batch_size : (k + 1) * batch_size] for k in range(count)]))
    return plans


class ClipStream:
    """A worker's clips read front to back from a :class:`RemoteShardSet` (picklable).

    ``reset(block, needed)`` starts a pass over ``block`` (entries in stream order) that reads
    only the clips whose keys are in ``needed``; calling it with an entry reads on until that
    clip and returns its :class:`RawClip`. Bytes of clips read but not yet used are held until
    ``release``; a clip that could not be read raises its ``DataFormatError`` when used."""

    def __init__(self, shards: RemoteShardSet):
        self.shards = shards
        self.reset([], set())

    def reset(self, block: Sequence[ClipEntry], needed: set[str]) -> None:
        self.block, self.needed, self.cursor = list(block), set(needed), 0
        self.held: dict[str, bytes | DataFormatError] = {}
        # per position: the end byte of the last needed clip of the same shard from here on
        self.until: list[int] = [0] * len(self.block)
        last: dict[str, int] = {}
        for p in range(len(self.block) - 1, -1, -1):
            e = self.block[p]
            if e.key in self.needed:
                last.setdefault(e.shard, e.offset + e.nbytes)
            self.until[p] = last.get(e.shard, 0)
            if p > 0 and self.block[p - 1].shard != e.shard:
                last.pop(e.shard, None)

    def __call__(self, entry: ClipEntry) -> RawClip:
        blob = self._bytes(entry)
        if isinstance(blob, DataFormatError):
            raise blob
        return self.shards.decode(entry, blob)

    def network_failure(self, entry: ClipEntry) -> RemoteUnavailableError | None:
        """Reads on until ``entry``; the network failure that lost it, if one did."""
        blob = self._bytes(entry)
        return blob if isinstance(blob, RemoteUnavailableError) else None

    def _bytes(self, entry: ClipEntry) -> bytes | DataFormatError:
        if entry.key not in self.held:
            self._read_until(entry.key)
        return self.held[entry.key]

    def _read_until(self, key: str) -> None:
        while self.cursor < len(self.block):
            p, e = self.cursor, self.block[self.cursor]
            self.cursor += 1
            if e.key in self.needed:
                try:
                    self.held[e.key] = self.shards.read_range(e.shard, e.offset, e.nbytes, self.until[p])
                except DataFormatError as exc:
                    self.held[e.key] = exc
            if e.key == key:
                return
        raise RuntimeError(f"clip {key} is not ahead in this worker's stream")

    def release(self, keys: Sequence[str]) -> None:
        for k in keys:
            self.held.pop(k, None)


class StreamingTrainDataset(TrainClipDataset):
    """:class:`TrainClipDataset` over a remote shard set, in the streaming order of the module
    docstring; the same batch contract, ``__len__``, epoch and resume interface. ``num_workers``
    must be the DataLoader's."""

    def __init__(
        self,
        shards: RemoteShardSet,
        clips: Sequence[ClipEntry],
        transform: ClipTransform,
        batch_size: int,
        sub_clip_len: int,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        augment: bool = True,
        warn_interval_s: float = 30.0,
        num_workers: int = 0,
        shuffle_buffer: int = 4,
    ):
        super().__init__(
            ClipStream(shards),
            clips,
            transform,
            batch_size,
            sub_clip_len,
            seed,
            rank,
            world_size,
            augment,
            warn_interval_s,
        )
        self.streams, self.shuffle_buffer = max(1, int(num_workers)), int(shuffle_buffer)
        if self.shuffle_buffer < 0:
            raise ConfigError(f"data.shuffle_buffer must be >= 0, got {shuffle_buffer}")
        self._ahead: dict[int, dict | None] = {}
        self._last_good: dict | None = None
        self._network_error: RemoteUnavailableError | None = None  # the last clip lost to the network

    def plan(self, epoch: int | None = None) -> list[WorkerPlan]:
        e = self.epoch if epoch is None else epoch
        return stream_plan(
            self.clips, self.batch_size, self.seed, e, self.rank, self.world_size, self.streams, self.shuffle_buffer
        )

    def batch_keys(self, epoch: int | None = None) -> list[list[str]]:
        plans = self.plan(epoch)
        return [
            [self.clips[i].key for i in plans[j % self.streams].batches[j // self.streams]]
            for j in range(self.num_batches)
        ]

    def __iter__(self) -> Iterator[ClipBatch]:
        wid, nw = worker_slot()
        if nw != self.streams:
            raise ConfigError(f"the streaming dataset was planned for {self.streams} loader worker(s), runs in {nw}")
        plan = self.plan()[wid]
        k0 = max(0, -(-(self.start_batch - wid) // nw))  # this worker's batches before start_batch
        needed = {self.clips[i].key for b in plan.batches[k0:] for i in b}
        self.read_clip.reset([self.clips[i] for i in plan.block], needed)
        self._ahead, self._last_good = {}, None
        for k in range(k0, len(plan.batches)):
            yield self._stream_batch(plan.batches[k], lambda k=k: (i for b in plan.batches[k + 1 :] for i in b))
            self.read_clip.release([self.clips[i].key for i in plan.batches[k]])
        self.read_clip.reset([], set())
        self.read_clip.shards.reader.close()

    def _draw(self, i: int, bad: list[str], lost: list[str]) -> dict | None:
        """Clip ``i``'s sample; None if it is corrupt (key added to ``bad``) or lost to the
        network (key added to ``lost``)."""
        error = self.read_clip.network_failure(self.clips[i])
        if error is None:
            return self._sample(i, bad)
        self._warn(f"network failure, clip {self.clips[i].key} not read: {error}")
        self._network_error = error
        lost.append(self.clips[i].key)
        return None

    def _take(self, i: int, bad: list[str], lost: list[str]) -> dict | None:
        return self._ahead.pop(i) if i in self._ahead else self._draw(i, bad, lost)

    def _stream_batch(self, idx: list[int], later: Callable[[], Iterator[int]]) -> ClipBatch:
        bad: list[str] = []  # keys of the clips that failed (the datamodule counts distinct ones)
        lost: list[str] = []  # keys of the clips the network lost (counted apart, stop the run)
        samples = [self._take(i, bad, lost) for i in idx]
        good = [s for s in samples if s is not None]
        skipped = sum(s is None and self.clips[i].key not in lost for i, s in zip(idx, samples))
        if not good and self._last_good is not None:
            good = [self._last_good]
        if not good and not lost:  # the worker's first batch is all corrupt: borrow its next good clip
            for i in later():
                if i not in self._ahead:
                    self._ahead[i] = self._draw(i, bad, lost)
                if self._ahead[i] is not None:
                    good = [self._ahead[i]]
                    break
                if lost:
                    break
        if not good and lost:
            raise self._network_error
        if not good:
            raise DataFormatError(self.clips[idx[0]].key, "every clip of this worker's epoch is corrupt")
        self._last_good = good[-1]
        filled = [s if s is not None else good[k % len(good)] for k, s in enumerate(samples)]
        read = ReadReport(corrupt_skipped=skipped, corrupt_keys=bad)
        if lost:
            read.network_lost_keys, read.network_error = lost, str(self._network_error)
        return collate(filled, self.sub_clip_len, read)


def streaming_dataset(
    shards: RemoteShardSet,
    clips: Sequence[ClipEntry],
    transform: ClipTransform,
    cfg: DataConfig,
    seed: int,
    rank: int,
    world_size: int,
    batch_size: int,
) -> StreamingTrainDataset:
    """The streaming training dataset of the ``data`` config ``cfg``; ``batch_size`` is the clips of
    one rank's optimizer step (:class:`dvlo4d.data.batch_plan.BatchPlan`)."""
    return StreamingTrainDataset(
        shards,
        clips,
        transform,
        int(batch_size),
        cfg.sub_clip_len,
        seed,
        rank,
        world_size,
        cfg.augment,
        cfg.corrupt_warn_interval_s,
        cfg.num_workers,
        cfg.shuffle_buffer,
    )
