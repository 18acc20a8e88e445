"""The torch side of the data: self-batching datasets of training clips (:class:`TrainClipDataset`)
and evaluation chunks (:class:`SequenceChunkDataset`), and the loader that hands their batches out
and resumes (:class:`ClipLoader`). :class:`dvlo4d.data.datamodule.ClipDataModule` builds them.

Training (``TrainClipDataset``):

* The epoch's clip order is a pure function of ``(seed, epoch, rank, world_size)``
  (:func:`epoch_batches`): every rank permutes the FULL clip list with ``(seed, epoch)``, keeps
  ``n = N // (B * world_size)`` global batches (the remainder is dropped) and takes global batch
  ``j * world_size + rank`` as its batch ``j``. So every rank yields exactly ``n`` batches (no DDP
  hang) and ``__len__`` is exact.
* A clip is read with one seek and one contiguous read (the manifest has its byte range), so the
  shuffle is a true per-clip shuffle across all shards with no sample buffer; the cost is one
  seek per clip (~150 MB at full size), i.e. streaming speed.
* With ``W`` loader workers, worker ``w`` builds batches ``start + w, start + w + W, ...``; the
  DataLoader takes batches from the workers round-robin, so batches arrive in order ``0..n-1``
  whatever ``W`` is, and every batch is collated from whole clips inside one worker.
* Exact resume: the loader (:class:`ClipLoader`) has ``state_dict() -> {"epoch",
  "batches_done"}`` and ``load_state_dict()``; a resumed epoch starts at batch ``batches_done``
  without reading the skipped clips. Every rank consumed the same number of batches, so rank 0's
  state is valid on every rank.
* A clip whose shard members are corrupt or truncated is skipped with a rate-limited warning;
  its slot in the batch is filled with a good clip of the same batch (else the next good clip of
  the rank's epoch list), so batch shapes and batch counts never change. Each batch carries
  ``corrupt_skipped`` and the keys of the clips that failed (``corrupt_keys``), which the
  datamodule counts.
* Loader workers ignore SIGINT/SIGTERM/SIGUSR1/SIGUSR2 (:func:`worker_init`): a signal to the
  whole process group (scancel, a scheduler's pre-emption, Ctrl-C) reaches the main process,
  which saves and stops (:class:`dvlo4d.training.callbacks.PreemptionHandler`), instead of
  killing a worker and the job.

Validation/test (``SequenceChunkDataset``): the whole sequences of one rank, each streamed in
frame order in chunks of ``clip_len`` pairs (batch size 1, each with its ``ChunkPosition``).
A rank with no sequence gets one :class:`~dvlo4d.data.clip_batch.PaddingBatch` that the evaluation step
skips: Lightning refuses an empty loader on one rank, and every rank must reach the epoch-end
gather. The chunks arrive in frame order with at most ONE loader worker. A corrupt chunk is
skipped and counted, and the next chunk of that sequence is flagged a first chunk (the
memory restarts there); the count travels with the rank's next evaluation batch (skips after its
last batch on a padding batch of their own, which takes the place of a skipped chunk's). A shard
server unreachable past ``data.remote_retry_window_s`` is no skip: the evaluation fails with the
:class:`~dvlo4d.errors.RemoteUnavailableError` (exit 75), so that a validation never shrinks to
the sequences that happened to load.
"""

from __future__ import annotations

import functools
import logging
import os
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from dvlo4d.data.clip_batch import ClipBatch, PaddingBatch, ReadReport
from dvlo4d.data.clip_cache import ClipCache
from dvlo4d.data.sequence_walk import chunk_spans
from dvlo4d.data.shards import RawClip, ShardSet
from dvlo4d.data.transforms import ClipTransform, collate
from dvlo4d.errors import ConfigError, DataFormatError, RemoteUnavailableError

WORKER_IGNORED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2, signal.SIGHUP)

log = logging.getLogger(__name__)


class RateLimitedWarning:
    """Log a warning at most once per ``interval_s`` seconds (per process); counts the rest."""

    def __init__(self, interval_s: float):
        self.interval_s = interval_s
        self._last = -float("inf")
        self._suppressed = 0

    def __call__(self, message: str) -> None:
        now = time.monotonic()
        if now - self._last < self.interval_s:
            self._suppressed += 1
            return
        extra = f" ({self._suppressed} similar warning(s) suppressed)" if self._suppressed else ""
        log.warning("%s%s", message, extra)
        self._last, self._suppressed = now, 0


# ----------------------------------------------------------------------------- orderings and workers


def epoch_batches(
    num_clips: int, batch_size: int, seed: int, epoch: int, rank: int, world_size: int
) -> list[list[int]]:
    """Clip indices of every batch of ``rank`` in ``epoch``: a pure function of its arguments."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside world size {world_size}")
    order = np.random.default_rng([seed & 0xFFFFFFFF, epoch, 0xC11F]).permutation(num_clips)
    n = num_clips // (batch_size * world_size)
    starts = (np.arange(n) * world_size + rank) * batch_size
    return [order[s : s + batch_size].tolist() for s in starts]


def worker_init(worker_id: int, rank: int = 0) -> None:
    """Loader worker start-up: ignore the pre-emption signals (torch's workers die of SIGTERM
    from anyone but their parent; the main process handles the signal and shuts the workers down),
    then Lightning's worker seeding when ``seed_everything(workers=True)`` asked for it."""
    for sig in WORKER_IGNORED_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    if os.environ.get("PL_SEED_WORKERS") == "1":
        from lightning.fabric.utilities.seed import pl_worker_init_function

        pl_worker_init_function(worker_id, rank=rank)


def worker_slot() -> tuple[int, int]:
    """(this loader worker's id, the number of workers); (0, 1) in the main process."""
    info = get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


# ----------------------------------------------------------------------------- training


class TrainClipDataset(IterableDataset):
    """Batches of whole, transformed clips for one rank (see the module docstring).

    ``read_clip(entry) -> RawClip`` reads a clip (``ShardSet.read_clip`` or any other source);
    ``clips`` are the entries (objects with ``.key``) in a fixed order."""

    def __init__(
        self,
        read_clip: Callable[[Any], RawClip],
        clips: Sequence[Any],
        transform: ClipTransform,
        batch_size: int,
        sub_clip_len: int,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        augment: bool = True,
        warn_interval_s: float = 30.0,
        cache: ClipCache | None = None,
    ):
        super().__init__()
        if cache is not None and augment:
            raise ConfigError("data.cache_mb needs data.augment=false: augmented clips differ every epoch")
        self.read_clip, self.clips, self.transform, self.cache = read_clip, list(clips), transform, cache
        self.batch_size, self.sub_clip_len, self.seed = int(batch_size), int(sub_clip_len), int(seed)
        self.rank, self.world_size, self.augment = int(rank), int(world_size), bool(augment)
        self.epoch, self.start_batch = 0, 0
        self._warn = RateLimitedWarning(warn_interval_s)
        if self.num_batches == 0:
            raise ConfigError(
                f"{len(self.clips)} training clips are fewer than one global batch of "
                f"{self.batch_size} x {self.world_size} ranks"
            )

    @property
    def num_batches(self) -> int:
        return len(self.clips) // (self.batch_size * self.world_size)

    def __len__(self) -> int:
        return self.num_batches

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def set_start_batch(self, start: int) -> None:
        """Skip the first ``start`` batches of the epoch (resume), without reading them."""
        self.start_batch = int(start)

    def batch_keys(self, epoch: int | None = None) -> list[list[str]]:
        """The clip keys of this rank's batches in ``epoch`` (default: the current one)."""
        e = self.epoch if epoch is None else epoch
        idx = epoch_batches(len(self.clips), self.batch_size, self.seed, e, self.rank, self.world_size)
        return [[self.clips[i].key for i in b] for b in idx]

    def __iter__(self) -> Iterator[ClipBatch]:
        wid, nw = worker_slot()
        batches = epoch_batches(len(self.clips), self.batch_size, self.seed, self.epoch, self.rank, self.world_size)
        flat = [i for b in batches for i in b]
        for j in range(self.start_batch + wid, len(batches), nw):
            yield self._batch(batches[j], flat[(j + 1) * self.batch_size :] + flat[: j * self.batch_size])

    def _sample(self, i: int, bad: list[str]) -> dict | None:
        entry = self.clips[i]
        try:
            if self.cache is not None:
                return self.cache(entry, self.epoch)
            return self.transform(self.read_clip(entry), self.epoch, self.augment, entry.key, reverse=True)
        except DataFormatError as exc:
            self._warn(f"skipping corrupt clip {entry.key}: {exc}")
            bad.append(entry.key)
            return None

    def _batch(self, idx: list[int], fallback: list[int]) -> ClipBatch:
        bad: list[str] = []
        samples = [self._sample(i, bad) for i in idx]
        good = [s for s in samples if s is not None]
        skipped = len(samples) - len(good)
        for i in fallback:
            if good:
                break
            s = self._sample(i, bad)
            skipped += s is None
            good += [s] if s is not None else []
        if not good:
            raise DataFormatError(self.clips[idx[0]].key, "every clip of this rank's epoch is corrupt")
        filled = [s if s is not None else good[k % len(good)] for k, s in enumerate(samples)]
        return collate(filled, self.sub_clip_len, ReadReport(corrupt_skipped=skipped, corrupt_keys=bad))


# ----------------------------------------------------------------------------- evaluation


class SequenceChunkDataset(IterableDataset):
    """Chunks of ``chunk_len`` pairs (after frame skipping) of whole sequences, in frame order."""

    def __init__(
        self,
        shards: ShardSet | None,
        sequences: Sequence[str],
        transform: ClipTransform,
        chunk_len: int,
        sub_clip_len: int,
        warn_interval_s: float = 30.0,
        padding: bool = False,
    ):
        super().__init__()
        self.shards, self.sequences, self.transform = shards, list(sequences), transform
        self.chunk_len, self.sub_clip_len = int(chunk_len), int(sub_clip_len)
        self._warn = RateLimitedWarning(warn_interval_s)
        step = transform.frame_step
        self.plan = [  # (sequence, chunk) in frame order, sequence by sequence
            (s, span)
            for s in self.sequences
            for span in chunk_spans(int(shards.sequences[s]["num_frames"]), step, self.chunk_len)
        ]
        # a rank without a sequence yields one batch to skip (see the module docstring)
        self.padding = bool(padding) and not self.plan

    def __len__(self) -> int:
        return 1 if self.padding else len(self.plan)

    def __iter__(self) -> Iterator[ClipBatch | PaddingBatch]:
        wid, nw = worker_slot()
        if self.padding:
            if wid == 0:
                yield PaddingBatch()
            return
        skipped, restart = 0, False  # chunks skipped since the last batch; restart the sequence
        bad: list[str] = []
        for j in range(wid, len(self.plan), nw):
            seq, span = self.plan[j]
            restart = restart and span.index > 0
            try:
                raw = self.shards.read_frames(seq, span.first_frame, span.last_frame)
            except RemoteUnavailableError:
                raise  # an outage past the retry window: the evaluation fails visibly, never shrinks
            except DataFormatError as exc:
                self._warn(f"skipping corrupt chunk {span.index} of sequence {seq}: {exc}")
                skipped, restart = skipped + 1, True
                bad.append(f"{seq}/chunk{span.index}")
                continue
            batch = collate(
                [self.transform(raw, 0, False, seq)],
                self.sub_clip_len,
                ReadReport(corrupt_skipped=skipped, corrupt_keys=bad),
            )
            batch.chunk = span.position(restart)
            skipped, restart, bad = 0, False, []
            yield batch
        if bad:  # chunks skipped after the last batch: counted on a batch with nothing to score
            yield PaddingBatch(ReadReport(corrupt_skipped=skipped, corrupt_keys=bad))


# ----------------------------------------------------------------------------- loader


class ClipLoader(DataLoader):
    """A DataLoader over a self-batching dataset that counts what it handed out.

    ``state_dict()``/``load_state_dict()`` make it a stateful loader for Lightning's fit loop
    (training resume); ``on_batch(batch)`` runs in the main process for every batch."""

    def __init__(
        self,
        dataset: IterableDataset,
        num_workers: int,
        prefetch_factor: int,
        epoch_fn: Callable[[], int] | None = None,
        on_batch: Callable[[ClipBatch | PaddingBatch], None] | None = None,
        rank: int = 0,
    ):
        super().__init__(
            dataset,
            batch_size=None,
            num_workers=num_workers,
            prefetch_factor=prefetch_factor if num_workers > 0 else None,
            worker_init_fn=functools.partial(worker_init, rank=rank),
        )
        self._epoch_fn, self._on_batch = epoch_fn, on_batch
        self._resume: dict | None = None
        self._epoch, self._done = 0, 0

    def __iter__(self) -> Iterator[ClipBatch | PaddingBatch]:
        if self._epoch_fn is not None and hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(self._epoch_fn())
        self._epoch = getattr(self.dataset, "epoch", 0)
        start = 0
        if self._resume is not None and int(self._resume["epoch"]) == self._epoch:
            start = int(self._resume["batches_done"])
        self._resume = None
        if hasattr(self.dataset, "set_start_batch"):
            self.dataset.set_start_batch(start)
        self._done = start
        return self._counted(super().__iter__())

    def _counted(self, it: Iterator[ClipBatch | PaddingBatch]) -> Iterator[ClipBatch | PaddingBatch]:
        for batch in it:
            self._done += 1
            if self._on_batch is not None:
                self._on_batch(batch)
            yield batch

    def state_dict(self) -> dict[str, int]:
        """``{"epoch", "batches_done"}``: the position in the current epoch."""
        if self._resume is not None:
            return dict(self._resume)
        return {"epoch": self._epoch, "batches_done": self._done}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Resume at ``state`` on the next iteration of the same epoch."""
        self._resume = {"epoch": int(state["epoch"]), "batches_done": int(state["batches_done"])}
