"""``ClipDataModule``: the LightningDataModule of training clips and evaluation sequences from
clip shards, for many GPUs.

* Set-up (:meth:`ClipDataModule.setup`) opens the shard sets of the config (local folders or
  remote sets, :func:`dvlo4d.data.remote.open_shard_set`) and checks them against it: the clip
  length and frame step, the model's camera count, ground truth where a split needs it, whole
  clips for training and whole ``sequences`` sets for evaluation.
* Training: one loader batch holds the clips of one optimizer step of this rank
  (:class:`dvlo4d.data.batch_plan.BatchPlan`), from a
  :class:`~dvlo4d.data.datasets.TrainClipDataset` (local shards: per-clip shuffle) or a
  :class:`~dvlo4d.data.streaming.StreamingTrainDataset` (remote shards: shard by shard).
* Validation/test: whole sequences, assigned to ranks by greedy longest-processing-time on their
  pair counts (:func:`assign_sequences`), read by a
  :class:`~dvlo4d.data.datasets.SequenceChunkDataset`. Ranks may get different numbers of
  batches: the evaluation step must run no per-step collective (the trajectory metric gathers at
  epoch end).
* Corrupt data: the main process collects the distinct keys of the clips and chunks the loaders
  skipped (:attr:`ClipDataModule.corrupt_samples` counts distinct clips, not retries) and stops
  the run with an error naming the shards once more than ``data.max_corrupt_fraction`` of the
  training clips are corrupt (corrupt evaluation chunks are counted, not limited: one bad chunk
  must not end a long run).
* Exact resume: Lightning saves and restores the training loader's ``{"epoch",
  "batches_done"}`` with the fit loop, and the datamodule's own ``state_dict`` carries the same.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import lightning as L

from dvlo4d.data.batch_plan import BatchPlan, batch_plan_of
from dvlo4d.data.clip_batch import ClipBatch, PaddingBatch
from dvlo4d.data.clip_cache import ClipCache
from dvlo4d.data.config import DataConfig
from dvlo4d.data.datasets import ClipLoader, SequenceChunkDataset, TrainClipDataset
from dvlo4d.data.remote import RemoteShardSet, open_shard_set
from dvlo4d.data.shards import ClipEntry, ShardSet
from dvlo4d.data.streaming import streaming_dataset
from dvlo4d.data.transforms import ClipTransform
from dvlo4d.errors import ConfigError, DataFormatError

# ----------------------------------------------------------------------------- sequences


def assign_sequences(num_pairs: dict[str, int], world_size: int) -> list[list[str]]:
    """Whole sequences per rank, balanced by length (greedy LPT; ties to the lowest rank);
    each rank's sequences in id order."""
    loads = [0] * world_size
    ranks: list[list[str]] = [[] for _ in range(world_size)]
    for seq in sorted(num_pairs, key=lambda s: (-num_pairs[s], s)):
        r = min(range(world_size), key=lambda i: (loads[i], i))
        loads[r] += num_pairs[seq]
        ranks[r].append(seq)
    return [sorted(r) for r in ranks]


def sequence_ids(values: Sequence[Any]) -> list[str]:
    """Sequence ids from the config. YAML reads an unquoted ``07`` as the integer 7 (octal), so
    one-digit ids are zero-padded back to KITTI's two digits."""
    ids = [str(v) for v in values]
    return [f"{int(v):02d}" if v.isdigit() and len(v) == 1 else v for v in ids]


# ----------------------------------------------------------------------------- the datamodule


class ClipDataModule(L.LightningDataModule):
    """Clips for training, whole sequences for validation/test (see the module docstring).

    ``ClipDataModule(cfg.data, seed=cfg.run.seed)``; rank and world size come from the Trainer
    in :meth:`setup` (``rank``/``world_size`` override them, for tests and tools). With
    ``num_cameras`` (the model's N_c) every shard set must hold that many cameras."""

    def __init__(
        self,
        cfg: DataConfig,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        num_cameras: int | None = None,
    ):
        super().__init__()
        self.cfg, self.seed = cfg, int(seed)
        self.num_cameras = num_cameras
        self._rank_arg, self._world_arg = rank, world_size
        self.rank, self.world_size = rank or 0, world_size or 1
        self.train_shards: ShardSet | None = None
        self.eval_shards: dict[str, ShardSet] = {}
        self.corrupt: dict[str, set[str]] = {"train": set(), "val": set(), "test": set()}  # distinct keys
        self._totals: dict[str, int] = {}  # clips (train) / chunks (val, test) of each split on this rank
        self._epoch = 0
        self._resume: dict | None = None
        self._train_loader: ClipLoader | None = None
        self._cache: ClipCache | None = None

    # -- set-up

    def setup(self, stage: str | None = None) -> None:
        trainer = self.trainer
        self.rank = self._rank_arg if self._rank_arg is not None else (trainer.global_rank if trainer else 0)
        self.world_size = self._world_arg if self._world_arg is not None else (trainer.world_size if trainer else 1)
        self.batch_plan: BatchPlan = batch_plan_of(self.cfg, self.world_size)  # the run's one plan
        self.transform = ClipTransform.from_config(self.cfg, self.seed)
        if stage in (None, "fit"):
            self.train_shards = open_shard_set(self.cfg.train_shards, self.cfg)
            self._check_train_shards(self.train_shards)
            self._check_cameras(self.train_shards)
            self._check_labeled(self.train_shards, sequence_ids(self.cfg.train_sequences), "train")
        for split, want in (("val", stage in (None, "fit", "validate")), ("test", stage in (None, "test"))):
            sequences = sequence_ids(getattr(self.cfg, f"{split}_sequences"))
            if want and sequences:
                shards = open_shard_set(getattr(self.cfg, f"{split}_shards"), self.cfg)
                if shards.kind != "sequences":
                    raise DataFormatError(
                        shards.root,
                        f"{split} needs a 'sequences' shard set (dvlo4d shards "
                        f"--kind sequences), this one holds '{shards.kind}'",
                    )
                shards.clips_of(sequences)
                self._check_cameras(shards)
                for s in sequences:
                    shards.sequence_clips(s)
                if split == "val":  # the validation metric needs the ground truth
                    self._check_labeled(shards, sequences, split)
                self.eval_shards[split] = shards

    def _check_cameras(self, shards: ShardSet) -> None:
        if self.num_cameras is not None and shards.num_cameras != self.num_cameras:
            raise ConfigError(
                f"{shards.root}: the shards hold {shards.num_cameras} camera(s) per frame, the model "
                f"model.num_cameras={self.num_cameras}"
            )

    @staticmethod
    def _check_labeled(shards: ShardSet, sequences: list[str], split: str) -> None:
        shards.clips_of(sequences)  # unknown sequences: a clear error first
        unlabeled = [s for s in sequences if not shards.sequences[s].get("labeled", True)]
        if unlabeled:
            sources = ", ".join(str(shards.sequences[s].get("source", "?")) for s in unlabeled)
            raise ConfigError(
                f"{shards.root}: {split} sequence(s) {', '.join(unlabeled)} have no ground-truth poses "
                f"(written from {sources} without a poses file): {split} needs labeled sequences; "
                f"add the poses (KITTI poses/<seq>.txt) and re-run `dvlo4d shards`, or drop them "
                f"from data.{split}_sequences"
            )

    def _check_train_shards(self, shards: ShardSet) -> None:
        step, T = self.cfg.frame_step, self.cfg.clip_len
        if shards.clip_len % step or shards.clip_len // step != T:
            raise ConfigError(
                f"{shards.root}: shards hold clips of {shards.clip_len} pairs; with data.frame_step={step} "
                f"data.clip_len must be {shards.clip_len // step} (got {T}); or write shards with "
                f"--clip-len {T * step}"
            )
        short = [c.key for c in shards.clips if c.num_pairs != shards.clip_len]
        if short:
            raise DataFormatError(shards.root, f"training needs whole clips; {short[0]} is shorter")

    # -- training

    def train_dataset(self) -> TrainClipDataset:
        if self.train_shards is None:
            raise RuntimeError("call setup('fit') first")
        clips: list[ClipEntry] = self.train_shards.clips_of(sequence_ids(self.cfg.train_sequences))
        if isinstance(self.train_shards, RemoteShardSet):  # shard-level streaming (streaming.py)
            if self.cfg.cache_mb > 0:
                raise ConfigError("data.cache_mb works on local shard folders only; remote shards stream")
            return streaming_dataset(
                self.train_shards,
                clips,
                self.transform,
                self.cfg,
                self.seed,
                self.rank,
                self.world_size,
                self.batch_plan.rank_step_clips,
            )
        # one loader batch = the clips of one optimizer step of this rank (all its micro-batches)
        return TrainClipDataset(
            self.train_shards.read_clip,
            clips,
            self.transform,
            self.batch_plan.rank_step_clips,
            self.cfg.sub_clip_len,
            self.seed,
            self.rank,
            self.world_size,
            self.cfg.augment,
            self.cfg.corrupt_warn_interval_s,
            self._clip_cache(),
        )

    @property
    def train_clip_count(self) -> int:
        """Training clips of the configured sequences (0 before ``setup('fit')``)."""
        if self.train_shards is None:
            return 0
        return len(self.train_shards.clips_of(sequence_ids(self.cfg.train_sequences)))

    def _clip_cache(self) -> ClipCache | None:
        """One in-memory clip cache per datamodule (kept across epochs), or None (``data.cache_mb``)."""
        if self.cfg.cache_mb <= 0:
            return None
        if self.cfg.num_workers != 0:
            raise ConfigError(
                f"data.cache_mb={self.cfg.cache_mb} needs data.num_workers=0: the cache lives in the "
                f"training process (loader workers restart every epoch and would lose it)"
            )
        if self._cache is None:
            self._cache = ClipCache(self.train_shards.read_clip, self.transform, self.cfg.cache_mb)
        return self._cache

    def train_dataloader(self) -> ClipLoader:
        dataset = self.train_dataset()
        self._totals["train"] = len(dataset.clips)
        loader = ClipLoader(
            dataset,
            self.cfg.num_workers,
            self.cfg.prefetch_factor,
            epoch_fn=self._current_epoch,
            on_batch=functools.partial(self._count, "train"),
            rank=self.rank,
        )
        if self._resume is not None:
            loader.load_state_dict(self._resume)
            self._resume = None
        self._train_loader = loader
        return loader

    def _current_epoch(self) -> int:
        return self.trainer.current_epoch if self.trainer is not None else self._epoch

    def set_epoch(self, epoch: int) -> None:
        """The epoch of the next training iteration when no Trainer is attached."""
        self._epoch = int(epoch)

    @property
    def corrupt_samples(self) -> int:
        """Distinct corrupt clips (training) and chunks (evaluation) this rank met so far."""
        return sum(len(v) for v in self.corrupt.values())

    def _count(self, split: str, batch: ClipBatch | PaddingBatch) -> None:
        """Main process, every batch: collect the distinct corrupt keys, stop training past the
        limit, and hand the running count to the step (``corrupt_total``)."""
        seen = self.corrupt[split]
        new = [k for k in batch.read.corrupt_keys if k not in seen]
        seen.update(new)
        batch.read.corrupt_total = len(seen)
        total, limit = self._totals.get(split, 0), self.cfg.max_corrupt_fraction
        if split == "train" and new and total and len(seen) > limit * total:  # evaluation only counts
            raise DataFormatError(
                self._shard_names(seen),
                f"{len(seen)} of {total} clips of the train split are corrupt, more than "
                f"data.max_corrupt_fraction={limit:g} (e.g. {', '.join(sorted(seen)[:5])}); check the shards (dvlo4d shards "
                f"re-writes them) or raise the limit",
            )

    def _shard_names(self, keys: set[str]) -> str:
        """The training shard file(s) holding clips ``keys``, for the error message."""
        names = sorted({str(self.train_shards.root / c.shard) for c in self.train_shards.clips if c.key in keys})
        return ", ".join(names) or "the shards"

    # -- evaluation

    def _eval_loader(self, split: str) -> ClipLoader:
        shards = self.eval_shards.get(split)
        sequences = sequence_ids(getattr(self.cfg, f"{split}_sequences")) if shards is not None else []
        mine: list[str] = []
        if sequences:
            step = self.cfg.frame_step
            pairs = {s: (int(shards.sequences[s]["num_frames"]) - 1) // step for s in sequences}
            mine = assign_sequences(pairs, self.world_size)[self.rank]
        dataset = SequenceChunkDataset(
            shards,
            mine,
            self.transform,
            self.cfg.clip_len,
            self.cfg.sub_clip_len,
            self.cfg.corrupt_warn_interval_s,
            padding=bool(sequences),
        )
        self._totals[split] = len(dataset.plan)
        workers = min(self.cfg.num_workers, 1)  # one worker keeps the chunks in frame order
        return ClipLoader(
            dataset, workers, self.cfg.prefetch_factor, on_batch=functools.partial(self._count, split), rank=self.rank
        )

    def val_dataloader(self) -> ClipLoader:
        return self._eval_loader("val")

    def test_dataloader(self) -> ClipLoader:
        return self._eval_loader("test")

    # -- resume

    def state_dict(self) -> dict[str, int]:
        """``{"epoch", "batches_done"}`` of the training stream (same as the loader's)."""
        if self._train_loader is not None:
            return self._train_loader.state_dict()
        return dict(self._resume) if self._resume else {"epoch": self._epoch, "batches_done": 0}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Resume the training stream at ``state`` (idempotent with the loader's own restore)."""
        state = {"epoch": int(state["epoch"]), "batches_done": int(state["batches_done"])}
        if self._train_loader is not None:
            self._train_loader.load_state_dict(state)
        else:
            self._resume = state
