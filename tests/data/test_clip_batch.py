"""The typed batch: micro-batches split the clips and share the control fields, and the batch
survives what the loaders and Lightning do to it (pickling to a worker, the move to a device)."""

from __future__ import annotations

import pickle

import pytest
import torch
from lightning.fabric.utilities.apply_func import move_data_to_device

from dvlo4d.data.clip_batch import TENSOR_FIELDS, ChunkPosition, ClipBatch, PaddingBatch, ReadReport
from tests.helpers.batches import clip_batch


def test_micro_batches_split_the_clips_and_share_the_control_fields():
    read = ReadReport(corrupt_skipped=1, corrupt_keys=["q", "r"], corrupt_total=2)
    batch = clip_batch(6, 2, sub_clip_len=3, read=read)
    parts = batch.micro_batches(3)
    assert [p.keys for p in parts] == [["c0", "c1"], ["c2", "c3"], ["c4", "c5"]]
    for name in TENSOR_FIELDS:
        assert torch.equal(torch.cat([getattr(p, name) for p in parts]), getattr(batch, name)), name
    assert all(p.read is read and p.sub_clip_len == 3 and p.clips == 2 and p.pairs == 2 for p in parts)
    assert batch.micro_batches(1) == [batch]
    with pytest.raises(ValueError, match="6 clips does not split into 4 micro-batches"):
        batch.micro_batches(4)


def test_a_batch_starts_its_clips_unless_it_is_a_later_chunk():
    batch = clip_batch(1, 2)
    assert batch.clip_start  # training clips
    batch.chunk = ChunkPosition(0, True, False)
    assert batch.clip_start
    batch.chunk = ChunkPosition(3, False, True)
    assert not batch.clip_start
    batch.chunk = ChunkPosition(4, True, False)  # the chunk after a skipped one restarts the memory
    assert batch.clip_start


def test_the_batch_keeps_its_type_and_control_fields_through_pickling_and_lightnings_move():
    batch = clip_batch(2, 3, read=ReadReport(corrupt_keys=["x"], network_lost_keys=["y"], network_error="gone"))
    batch.chunk = ChunkPosition(2, False, True)
    for moved in (pickle.loads(pickle.dumps(batch)), move_data_to_device(batch, torch.device("cpu")), batch.to("cpu")):
        assert isinstance(moved, ClipBatch)
        assert moved.read == batch.read and moved.chunk == batch.chunk and moved.keys == batch.keys
        assert all(torch.equal(getattr(moved, k), getattr(batch, k)) for k in TENSOR_FIELDS)
    padding = move_data_to_device(PaddingBatch(ReadReport(corrupt_skipped=2, corrupt_keys=["a/chunk1"])), "cpu")
    assert isinstance(padding, PaddingBatch) and padding.read.corrupt_keys == ["a/chunk1"]
