"""One walk over a sequence: the chunks of validation and of ``dvlo4d evaluate`` are the same."""

from __future__ import annotations

import types

import pytest

from dvlo4d.data import datasets
from dvlo4d.data.sequence_walk import chunk_spans, sequence_pairs
from dvlo4d.evaluation import evaluate


def _pairs_by_brute_force(num_frames: int, step: int) -> list[tuple[int, int]]:
    return [(a, a + step) for a in range(0, num_frames, step) if a + step < num_frames]


@pytest.mark.parametrize(
    "num_frames,step,chunk", [(2, 1, 5), (61, 1, 60), (62, 1, 60), (20, 2, 4), (21, 2, 4), (10, 3, 1)]
)
def test_chunks_cover_every_pair_once_and_share_their_boundary_frames(num_frames, step, chunk):
    spans = chunk_spans(num_frames, step, chunk)
    pairs = [(a, a + step) for s in spans for a in range(s.first_frame, s.last_frame, step)]
    assert pairs == _pairs_by_brute_force(num_frames, step)
    assert sequence_pairs(num_frames, step) == len(pairs)
    assert [s.index for s in spans] == list(range(len(spans)))
    assert all(a.last_frame == b.first_frame for a, b in zip(spans, spans[1:]))
    assert all((s.last_frame - s.first_frame) // step == chunk for s in spans[:-1])
    assert [s.is_last for s in spans] == [False] * (len(spans) - 1) + [True]
    assert [s.position().is_first for s in spans] == [True] + [False] * (len(spans) - 1)
    assert spans[-1].position(restart=True).is_first  # after a skipped chunk the memory restarts


def test_a_bad_step_or_chunk_length_is_an_error():
    with pytest.raises(ValueError, match="frame_step"):
        chunk_spans(10, 0, 4)
    with pytest.raises(ValueError, match="chunk_len"):
        chunk_spans(10, 1, 0)


class _Recorder:
    """A sequence that records which frames are read; the transform passes them through."""

    def __init__(self, num_frames: int, step: int):
        self.reads: list[tuple[int, int]] = []
        self.sequences = {"07": {"num_frames": num_frames}}  # the ShardSet side
        self.frame_step = step

    def read_frames(self, seq: str, first: int, last: int) -> tuple[int, int]:
        self.reads.append((first, last))
        return first, last

    def __call__(self, raw, *_):  # the ClipTransform side
        return raw


@pytest.mark.parametrize("num_frames,step,chunk", [(23, 1, 5), (23, 2, 5)])
def test_validation_and_evaluate_read_the_same_chunks(monkeypatch, num_frames, step, chunk):
    fake_collate = lambda samples, sub_clip_len, read=None: types.SimpleNamespace(frames=samples[0])  # noqa: E731
    monkeypatch.setattr(datasets, "collate", fake_collate)
    monkeypatch.setattr(evaluate, "collate", fake_collate)

    val = _Recorder(num_frames, step)
    dataset = datasets.SequenceChunkDataset(val, ["07"], val, chunk_len=chunk, sub_clip_len=1)
    by_validation = [(b.frames, b.chunk) for b in dataset]

    ev = _Recorder(num_frames, step)
    source = evaluate.SequenceSource("07", num_frames, None, None, lambda a, b: ev.read_frames("07", a, b))
    by_evaluate = [(b.frames, b.chunk) for b, _ in evaluate.sequence_chunks(source, ev, chunk)]

    assert by_validation == by_evaluate
    assert val.reads == ev.reads == [(s.first_frame, s.last_frame) for s in chunk_spans(num_frames, step, chunk)]
