"""ClipDataModule: rank/worker splits, epoch orders, batch contract, 5 Hz, resume, corrupt members,
evaluation sequences, set-up errors, and a Lightning fit/resume round."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import lightning as L
import pytest
import torch

from dvlo4d.config import load_config
from dvlo4d.data import shards as S
from dvlo4d.data.clip_batch import ClipBatch, PaddingBatch
from dvlo4d.data.datamodule import ClipDataModule, assign_sequences
from dvlo4d.data.datasets import epoch_batches
from dvlo4d.errors import ConfigError, DataFormatError
from dvlo4d.geometry import se3_inverse
from tests.helpers.kitti_files import make_kitti, write

B = 2


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("dm")
    truth = make_kitti(root / "kitti", {"00": 41, "01": 41, "07": 23, "08": 10, "09": 15})
    write(root / "kitti", root / "train", ["00", "01"], clip_len=4, stride=2, shard_size=400_000)
    write(root / "kitti", root / "val", ["07", "08", "09"], clip_len=4, kind="sequences", shard_size=400_000)
    return {"root": root, "truth": truth}


def config(data: dict, **over):
    base = {
        "train_shards": data["root"] / "train",
        "val_shards": data["root"] / "val",
        "test_shards": data["root"] / "val",
        "train_sequences": "[00,01]",
        "val_sequences": "[07,08,09]",
        "test_sequences": "[09]",
        "clip_len": 4,
        "batch_size": B,
        "num_workers": 0,
        "grid_h": 16,
        "grid_w": 128,
        "image_h": 32,
        "image_w": 96,
        "corrupt_warn_interval_s": 30.0,
    }
    base.update(over)
    return load_config(None, [f"data.{k}={v}" for k, v in base.items()]).data


def module(data: dict, rank: int = 0, world: int = 1, seed: int = 5, stage: str = "fit", **over) -> ClipDataModule:
    dm = ClipDataModule(config(data, **over), seed=seed, rank=rank, world_size=world)
    dm.setup(stage)
    return dm


def epoch_keys(dm: ClipDataModule, epoch: int) -> list[list[str]]:
    dm.set_epoch(epoch)
    return [b.keys for b in dm.train_dataloader()]


ALL_KEYS = [f"{s}_{f:06d}" for s in ("00", "01") for f in range(0, 37, 2)]  # 38 clips


@pytest.mark.slow
@pytest.mark.parametrize("world", [2, 3])
@pytest.mark.parametrize("workers", [0, 1, 2])
def test_ranks_get_disjoint_equal_splits_of_the_epoch(data, world, workers):
    n = len(ALL_KEYS) // (B * world)
    per_rank = []
    for rank in range(world):
        dm = module(data, rank, world, num_workers=workers)
        loader = dm.train_dataloader()
        assert len(loader) == n
        batches = epoch_keys(dm, 0)
        assert len(batches) == n and all(len(b) == B for b in batches)
        assert batches == dm.train_dataset().batch_keys(0)  # the same order whatever the workers
        per_rank.append([k for b in batches for k in b])
    flat = [k for r in per_rank for k in r]
    assert len(set(flat)) == len(flat) == n * B * world  # disjoint, remainder dropped
    assert set(flat) <= set(ALL_KEYS) and len(set(ALL_KEYS) - set(flat)) == len(ALL_KEYS) % (B * world)
    dm = module(data, 0, world, num_workers=workers)
    assert epoch_keys(dm, 1) != epoch_keys(dm, 0)
    assert epoch_keys(module(data, 0, world, num_workers=workers), 1) == epoch_keys(dm, 1)
    assert epoch_keys(module(data, 0, world, seed=6), 0) != epoch_keys(dm, 0)


def test_epoch_order_is_a_pure_function():
    a = epoch_batches(38, 2, 1, 4, 1, 3)
    assert a == epoch_batches(38, 2, 1, 4, 1, 3) and a != epoch_batches(38, 2, 1, 5, 1, 3)
    ranks = [epoch_batches(38, 2, 1, 4, r, 3) for r in range(3)]
    flat = [i for r in ranks for b in r for i in b]
    assert len(flat) == len(set(flat)) == 36  # 38 clips, global batch 6: 6 per rank, 2 dropped
    with pytest.raises(ValueError):
        epoch_batches(38, 2, 1, 0, 3, 3)


def test_workers_do_not_change_the_content(data):
    a = next(iter(module(data, num_workers=0).train_dataloader()))
    b = next(iter(module(data, num_workers=2).train_dataloader()))
    assert a.keys == b.keys
    for k in ("grids", "images", "lidar_to_image", "rel_poses", "frame_index"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k


def test_batch_contract_frames_in_order_and_ground_truth(data):
    dm = module(data, augment=False)
    batch = next(iter(dm.train_dataloader()))
    T = 4
    assert batch.grids.shape == (B, T + 1, 3, 16, 128) and batch.grids.dtype == torch.float32
    assert batch.images.shape == (B, T + 1, 1, 3, 32, 96) and batch.lidar_to_image.shape == (B, T + 1, 1, 3, 4)
    assert batch.rel_poses.shape == (B, T, 4, 4) and batch.image_size.tolist() == [[[20, 60]]] * B
    assert batch.sub_clip_len == 3 and batch.read.corrupt_skipped == 0
    for b, key in enumerate(batch.keys):
        seq, first = key.split("_")
        assert batch.sequence[b] == seq and "." not in key
        assert batch.frame_index[b].tolist() == list(range(int(first), int(first) + T + 1))
        P = data["truth"][seq]["P"][int(first) : int(first) + T + 1]
        assert torch.allclose(batch.rel_poses[b].double(), torch.from_numpy(se3_inverse(P[:-1]) @ P[1:]), atol=1e-5)
    T_s = batch.sub_clip_len
    walked = [i for s in range(0, T, T_s) for i in range(s, min(s + T_s, T))]  # the module's sub-clip walk
    assert walked == list(range(T))


def test_five_hz_training_clips(data):
    with pytest.raises(ConfigError, match="clip_len must be 2"):
        module(data, frame_step=2)
    dm = module(data, frame_step=2, clip_len=2, sub_clip_len=2, augment=False)  # a sub-clip fits in a clip
    batch = next(iter(dm.train_dataloader()))
    assert batch.rel_poses.shape == (B, 2, 4, 4) and batch.grids.shape[1] == 3
    for b, key in enumerate(batch.keys):
        seq, first = key.split("_")
        f = int(first)
        assert batch.frame_index[b].tolist() == [f, f + 2, f + 4]
        P = data["truth"][seq]["P"]
        ten_hz = [se3_inverse(P[i]) @ P[i + 1] for i in range(f, f + 4)]
        for k in range(2):
            expect = torch.from_numpy(ten_hz[2 * k] @ ten_hz[2 * k + 1])
            assert torch.allclose(batch.rel_poses[b, k].double(), expect, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [0, 2])
def test_resume_skips_consumed_batches_without_reading_them(data, monkeypatch, workers):
    full = module(data, num_workers=workers)
    full.set_epoch(1)
    loader = full.train_dataloader()
    seen = []
    for i, b in enumerate(loader):
        seen.append(b)
        if i == 2:
            assert loader.state_dict() == {"epoch": 1, "batches_done": 3}
    state = {"epoch": 1, "batches_done": 3}
    reads = []
    real = S.ShardSet.read_clip
    monkeypatch.setattr(S.ShardSet, "read_clip", lambda self, e, *a: reads.append(e.key) or real(self, e, *a))
    resumed = module(data, num_workers=workers)
    resumed.set_epoch(1)
    resumed.load_state_dict(state)
    rest = list(resumed.train_dataloader())
    assert [b.keys for b in rest] == [b.keys for b in seen[3:]]
    assert all(torch.equal(a.grids, b.grids) for a, b in zip(rest, seen[3:]))
    if workers == 0:
        assert sorted(reads) == sorted(k for b in seen[3:] for k in b.keys)
    assert resumed.state_dict() == {"epoch": 1, "batches_done": len(seen)}
    resumed.set_epoch(2)  # a resume state applies to its own epoch only
    assert len(list(resumed.train_dataloader())) == len(seen)


def _truncate_member(shard_root: Path, key: str, suffix: str = "002.bin") -> Path:
    """Cut the shard file in the middle of member ``key.suffix`` (the clip must be its shard's last)."""
    # the manifest, not ShardSet: a set with an already truncated shard is refused when opened
    clips = [S.ClipEntry.from_dict(c) for c in json.loads((shard_root / S.MANIFEST).read_text())["clips"]]
    entry = next(c for c in clips if c.key == key)
    assert [c for c in clips if c.shard == entry.shard][-1] == entry
    _, offset, size = next(m for m in entry.members if m[0] == suffix)
    path = shard_root / entry.shard
    with open(path, "r+b") as f:
        f.truncate(offset + size // 2)
    return path


def _last_in_shard(root: Path) -> set[str]:
    clips = S.ShardSet(root).clips
    return {c.key for i, c in enumerate(clips) if i + 1 == len(clips) or clips[i + 1].shard != c.shard}


@pytest.mark.parametrize("workers", [0, 2])
def test_corrupt_members_are_skipped_counted_and_warned(data, tmp_path, caplog, workers):
    shutil.copytree(data["root"] / "train", tmp_path / "train")
    dm = module(data, train_shards=tmp_path / "train", num_workers=workers)
    lasts = _last_in_shard(tmp_path / "train")
    hit = [(j, [k for k in b if k in lasts]) for j, b in enumerate(dm.train_dataset().batch_keys(0))]
    (j1, (v1,)), (j2, (v2,)) = [h for h in hit if len(h[1]) == 1][:2]
    # set up first: a shard truncated while the job runs (a fresh set-up refuses it by its size)
    dm = module(data, train_shards=tmp_path / "train", num_workers=workers, max_corrupt_fraction=0.1)
    paths = [_truncate_member(tmp_path / "train", v) for v in (v1, v2)]
    with caplog.at_level(logging.WARNING, logger="dvlo4d.data.datasets"):
        batches = list(dm.train_dataloader())
    assert len(batches) == len(dm.train_dataloader()) and all(len(b.keys) == B for b in batches)
    assert dm.corrupt_samples == 2 and [b.read.corrupt_skipped for b in batches].count(1) == 2
    for j, v in ((j1, v1), (j2, v2)):
        assert v not in batches[j].keys and batches[j].keys[0] == batches[j].keys[1]
        assert batches[j].read.corrupt_skipped == 1
    if workers == 0:  # the workers' log records do not reach caplog
        msgs = [r.getMessage() for r in caplog.records]
        assert len(msgs) == 1, "the second warning falls inside the rate-limit interval"
        assert str(paths[0]) in msgs[0] and f"{v1}.002.bin" in msgs[0] and "truncated" in msgs[0]


def test_validation_streams_whole_sequences_balanced_over_ranks(data):
    lengths = {"07": 22, "08": 9, "09": 14}
    assert assign_sequences(lengths, 2) == [["07"], ["08", "09"]]
    assert assign_sequences(lengths, 4) == [["07"], ["09"], ["08"], []]
    for world in (1, 2, 3):
        got = []
        for rank in range(world):
            dm = module(data, rank, world, num_workers=2)
            loader = dm.val_dataloader()
            assert loader.num_workers == 1  # one worker keeps the chunks in frame order
            chunks = list(loader)
            assert len(chunks) == len(loader)
            by_seq: dict[str, list[dict]] = {}
            for c in chunks:
                by_seq.setdefault(c.sequence[0], []).append(c)
            for seq, cs in by_seq.items():
                assert [c.chunk.index for c in cs] == list(range(len(cs)))
                assert [c.chunk.is_first for c in cs] == [True] + [False] * (len(cs) - 1)
                assert [c.chunk.is_last for c in cs] == [False] * (len(cs) - 1) + [True]
                frames = [cs[0].frame_index[0, 0].item()] + [f for c in cs for f in c.frame_index[0, 1:].tolist()]
                assert frames == list(range(lengths[seq] + 1))
                P = data["truth"][seq]["P"]
                rel = torch.cat([c.rel_poses[0] for c in cs]).double()
                assert torch.allclose(rel, torch.from_numpy(se3_inverse(P[:-1]) @ P[1:]), atol=1e-5)
                assert all(c.grids.shape[0] == 1 and c.rel_poses.shape[1] <= 4 for c in cs)
            got += list(by_seq)
        assert sorted(got) == ["07", "08", "09"]  # every sequence on exactly one rank
    test = module(data, stage="test").test_dataloader()
    assert {c.sequence[0] for c in test} == {"09"}


def test_validation_at_five_hz_and_corrupt_chunk(data, tmp_path):
    dm = module(data, stage="validate", frame_step=2, val_sequences="[07]")
    chunks = list(dm.val_dataloader())
    assert [c.frame_index[0].tolist() for c in chunks] == [[0, 2, 4, 6, 8], [8, 10, 12, 14, 16], [16, 18, 20, 22]]
    P = data["truth"]["07"]["P"]
    expect = torch.from_numpy(se3_inverse(P[18]) @ P[20])
    assert torch.allclose(chunks[2].rel_poses[0, 1].double(), expect, atol=1e-5)
    shutil.copytree(data["root"] / "val", tmp_path / "val")
    # cut the stored chunk of frames 4..8 at frame 5: output chunks 1 (frames 4..8) and 2 (8..12) are lost
    dm = module(data, stage="validate", val_shards=tmp_path / "val", val_sequences="[07]", max_corrupt_fraction=0.5)
    _truncate_member(tmp_path / "val", "07_000004", "001.png")  # while the job runs
    chunks = list(dm.val_dataloader())
    assert [c.chunk.index for c in chunks] == [0, 3, 4, 5]
    assert [c.chunk.is_first for c in chunks] == [True, True, False, False]
    assert chunks[1].read.corrupt_skipped == 2 and dm.corrupt_samples == 2


def test_setup_errors(data, tmp_path):
    shutil.copytree(data["root"] / "train", tmp_path / "train")
    next((tmp_path / "train").glob("*.tar")).unlink()
    with pytest.raises(DataFormatError, match="missing"):
        module(data, train_shards=tmp_path / "train")
    with pytest.raises(DataFormatError, match="manifest not found"):
        module(data, train_shards=tmp_path / "nowhere")
    with pytest.raises(DataFormatError, match="'sequences' shard set"):
        module(data, val_shards=data["root"] / "train")
    with pytest.raises(DataFormatError, match="not in this shard set"):
        module(data, train_sequences="[00,05]").train_dataloader()
    with pytest.raises(ConfigError, match="fewer than one global batch"):
        module(data, batch_size=20, world=2).train_dataloader()


class _Recorder(L.LightningModule):
    """Records the clip keys it trains on (module level: picklable)."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[tuple[int, tuple[str, ...]]] = []

    def training_step(self, batch, batch_idx):
        self.seen.append((self.current_epoch, tuple(batch.keys)))
        return (self.w * batch.rel_poses.mean()).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.0)


class _StopAt(L.Callback):
    def __init__(self, epoch: int, batch: int, path: Path):
        self.epoch, self.batch, self.path = epoch, batch, path

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.current_epoch == self.epoch and batch_idx == self.batch:
            trainer.save_checkpoint(self.path)
            raise KeyboardInterrupt  # a preemption right after the checkpoint


def _trainer(callbacks=()) -> L.Trainer:
    return L.Trainer(
        max_epochs=2,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        use_distributed_sampler=False,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        callbacks=list(callbacks),
    )


def test_lightning_fit_resumes_mid_epoch_at_the_next_batch(data, tmp_path):
    cfg = config(data, val_sequences="[]")
    straight = _Recorder()
    _trainer().fit(straight, datamodule=ClipDataModule(cfg, seed=3))
    n = len(straight.seen) // 2
    assert n == len(ALL_KEYS) // B and {e for e, _ in straight.seen} == {0, 1}
    assert straight.seen[:n] != [(0, k) for _, k in straight.seen[n:]]  # a new order in epoch 1
    first = _Recorder()
    trainer = _trainer([_StopAt(1, 4, tmp_path / "mid.ckpt")])
    with pytest.raises(SystemExit):  # Lightning's graceful shutdown on an interrupt
        trainer.fit(first, datamodule=ClipDataModule(cfg, seed=3))
    assert first.seen == straight.seen[: n + 5]
    resumed = _Recorder()
    _trainer().fit(resumed, datamodule=ClipDataModule(cfg, seed=3), ckpt_path=tmp_path / "mid.ckpt", weights_only=False)
    assert resumed.seen == straight.seen[n + 5 :]


def _batches(dm: ClipDataModule, epoch: int) -> list[dict]:
    dm.set_epoch(epoch)
    return list(dm.train_dataloader())


def test_clip_cache_serves_exactly_what_the_shards_give(data):
    """data.cache_mb: the same batches, bit for bit (reversed clips included), as reading and
    transforming every clip; the second epoch reads no shard; the budget caps what is kept."""
    plain = module(data, augment=False, reverse_prob=0.5)
    cached = module(data, augment=False, reverse_prob=0.5, cache_mb=64)
    reads = []
    read = cached.train_shards.read_clip
    cached.train_shards.read_clip = lambda entry: reads.append(entry.key) or read(entry)
    reversed_seen = 0
    for epoch in (0, 1, 2):
        n_reads = len(reads)
        got, want = _batches(cached, epoch), _batches(plain, epoch)
        assert len(got) == len(want) > 0
        for g, w in zip(got, want):
            assert g.keys == w.keys
            for k in ("grids", "images", "lidar_to_image", "image_size", "rel_poses", "frame_index"):
                assert torch.equal(getattr(g, k), getattr(w, k)), (epoch, k)
            reversed_seen += int((g.frame_index[:, 0] > g.frame_index[:, -1]).sum())
        if epoch > 0:
            assert len(reads) == n_reads  # served from memory
    assert reversed_seen > 0
    cache = cached._cache
    assert cache.hits > 0 and len(cache) == len(set(reads))

    small = module(data, augment=False, cache_mb=0.05)  # room for no clip of ~60 KB
    _batches(small, 0)
    assert len(small._cache) == 0 and small._cache.bytes == 0


@pytest.mark.parametrize(
    "over, message",
    [
        ({"augment": True}, "augment=false"),
        ({"augment": False, "num_workers": 1}, "num_workers=0"),
        ({"augment": False, "lidar_noise_sigma": 0.02}, "lidar_noise_sigma=0"),
    ],
)
def test_clip_cache_refuses_settings_it_would_get_wrong(data, over, message):
    with pytest.raises(ConfigError, match=message):  # refused with the config, before any data is read
        module(data, cache_mb=64, **over).train_dataloader()


def test_chunks_lost_after_a_sequences_last_batch_are_counted_too(data, tmp_path):
    """Skips after a rank's last evaluation batch went uncounted; they now travel
    on a padding batch of their own (nothing to score), in the place of the lost chunk's."""
    shutil.copytree(data["root"] / "val", tmp_path / "val")
    dm = module(data, stage="validate", val_shards=tmp_path / "val", val_sequences="[09]", max_corrupt_fraction=0.5)
    _truncate_member(tmp_path / "val", "09_000012", "001.png")  # the last stored chunk (frames 12..14)
    loader = dm.val_dataloader()
    chunks = list(loader)
    assert [c.chunk.index if isinstance(c, ClipBatch) else None for c in chunks] == [0, 1, 2, None] and len(
        chunks
    ) == len(loader)
    assert (
        isinstance(chunks[-1], PaddingBatch)
        and chunks[-1].read.corrupt_keys == ["09/chunk3"]
        and dm.corrupt_samples == 1
    )


def test_an_unreachable_server_fails_an_evaluation_instead_of_shrinking_it(data, monkeypatch):
    """An outage during validation dropped sequence 09 from val/*_mean silently."""
    from dvlo4d.errors import RemoteUnavailableError

    dm = module(data, stage="validate")

    def offline(*args, **kwargs):
        raise RemoteUnavailableError(
            "http://shards/val/val-000001.tar", "network failure: the server cannot be reached"
        )

    monkeypatch.setattr(S.ShardSet, "read_frames", offline)
    with pytest.raises(RemoteUnavailableError, match="cannot be reached"):
        list(dm.val_dataloader())
