"""The one walk over a whole sequence in frame order: chunks of ``chunk_len`` pairs of frames
``frame_step`` apart, consecutive chunks sharing their boundary frame. Validation
(:class:`dvlo4d.data.datasets.SequenceChunkDataset`), ``dvlo4d evaluate`` and every held-out
scorer (:func:`dvlo4d.evaluation.evaluate.sequence_chunks`) read a sequence through it, so the
memory of Section III-D is carried over the same chunks everywhere."""

from __future__ import annotations

from dataclasses import dataclass

from dvlo4d.data.clip_batch import ChunkPosition


@dataclass(frozen=True)
class ChunkSpan:
    """Chunk ``index`` of a sequence: frames ``first_frame .. last_frame`` (both read)."""

    index: int
    first_frame: int
    last_frame: int
    is_last: bool

    def position(self, restart: bool = False) -> ChunkPosition:
        """Its place for the memory: a first chunk (or one after a skipped chunk, ``restart``)
        empties the memory."""
        return ChunkPosition(self.index, self.index == 0 or restart, self.is_last)


def sequence_pairs(num_frames: int, frame_step: int) -> int:
    """Pairs of frames ``frame_step`` apart in a sequence of ``num_frames`` frames."""
    return (int(num_frames) - 1) // int(frame_step)


def chunk_spans(num_frames: int, frame_step: int, chunk_len: int) -> list[ChunkSpan]:
    """The chunks of a sequence: ``chunk_len`` pairs each (the last may be shorter), pair ``p``
    joining frames ``p * frame_step`` and ``(p + 1) * frame_step``; frames past the last whole
    step are not read."""
    if frame_step < 1 or chunk_len < 1:
        raise ValueError(f"frame_step and chunk_len must be >= 1, got {frame_step} and {chunk_len}")
    pairs = sequence_pairs(num_frames, frame_step)
    return [
        ChunkSpan(k, start * frame_step, min(start + chunk_len, pairs) * frame_step, start + chunk_len >= pairs)
        for k, start in enumerate(range(0, pairs, chunk_len))
    ]
