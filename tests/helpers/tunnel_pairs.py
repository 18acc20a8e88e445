"""Frame pairs of a short ``tunnel`` sequence as the network gets them (the demo recipe's transform)."""

from __future__ import annotations

from pathlib import Path

from dvlo4d.config import load_config
from dvlo4d.data.clip_batch import ClipBatch
from dvlo4d.data.synth import generate_dataset
from dvlo4d.data.transforms import ClipTransform
from dvlo4d.evaluation.evaluate import kitti_source, sequence_chunks
from tests.helpers.paths import REPO

DEMO = REPO / "conf" / "experiment" / "demo.yaml"


def tunnel_chunk(root: Path, frames: int = 40, seed: int = 3, pairs: int = 8) -> ClipBatch:
    """The last ``pairs`` pairs (B = 1) of a ``tunnel`` sequence 00 of ``frames`` frames written
    to ``root`` (at speed by then: the seed's vehicle starts from rest)."""
    generate_dataset(root, "tunnel", ["00"], frames, seed)
    transform = ClipTransform.from_config(load_config(DEMO).data, 0)
    return list(sequence_chunks(kitti_source(root, "00"), transform, pairs))[-1][0]
