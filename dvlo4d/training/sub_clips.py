"""Which pairs of a clip make each optimizer step (Temporal Clip Training, Section III-E).

A clip of T pairs is walked in sub-clips of T_s consecutive pairs; the Collective Average Loss
(Eq. 14) of one sub-clip is one optimizer step, or, with ``optim.sub_clips_per_step`` = k > 1,
the mean CAL of k consecutive sub-clips is (the T_s ablation with the number of optimizer steps
held equal, conf/experiment/ablation/ts1_th30_equal_steps.yaml). The memory banks run through all
of them in order; this module only says which pairs go together.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SubClip:
    """Pairs ``start .. stop - 1`` of a clip (pair i joins frames i and i + 1)."""

    start: int
    stop: int


def sub_clip_groups(pairs: int, sub_clip_len: int, per_step: int = 1) -> list[list[SubClip]]:
    """The sub-clips of a clip of ``pairs`` pairs, ``sub_clip_len`` pairs each (the last one
    shorter where T_s does not divide T), grouped ``per_step`` at a time into optimizer steps
    (the last group shorter where the count does not divide). In clip order, every pair once."""
    if pairs < 1 or sub_clip_len < 1 or per_step < 1:
        raise ValueError(f"pairs, sub_clip_len and per_step must be >= 1, got {pairs}, {sub_clip_len}, {per_step}")
    subs = [SubClip(start, min(start + sub_clip_len, pairs)) for start in range(0, pairs, sub_clip_len)]
    return [subs[first : first + per_step] for first in range(0, len(subs), per_step)]
