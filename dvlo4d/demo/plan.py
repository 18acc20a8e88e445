"""The demo's plan and its data: a synthetic world of training and held-out sequences (another
seed) and their shards, each reused when it is already there (:mod:`dvlo4d.demo`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.data.shards import MANIFEST, WriteConfig, write_shards
from dvlo4d.errors import DVLO4DError

DONE_MARKER = "training_done.json"  # in the run folder: a finished training run (what it trained)
WORLD_MARKER = "world.json"  # in the world folder: the preset its sequences were generated with


@dataclass
class DemoPlan:
    """What the demo generates and how long each part may take."""

    out: Path
    minutes: float = 10.0
    seed: int = 0
    preset: str = "tiny"  # the synthetic world's preset (dvlo4d.data.synth.presets): tiny or tunnel
    train_sequences: list[str] = field(default_factory=lambda: ["00", "01", "02", "03"])
    heldout_sequences: list[str] = field(default_factory=lambda: ["20", "21"])
    frames: int = 300
    heldout_frames: int = 300
    probe_frames: int = 21  # frames per probed stretch (3 stretches per held-out sequence)

    @property
    def kitti_root(self) -> Path:
        return self.out / "kitti"

    @property
    def train_shards(self) -> Path:
        return self.out / "shards" / "train"

    @property
    def heldout_shards(self) -> Path:
        return self.out / "shards" / "heldout"

    @property
    def eval_dir(self) -> Path:
        return self.out / "eval"

    def world_frames_todo(self) -> int:
        """Frames of the synthetic world still to generate."""
        return sum(
            n
            for seqs, n in ((self.train_sequences, self.frames), (self.heldout_sequences, self.heldout_frames))
            for s in seqs
            if not have_sequence(self.kitti_root, s, n)
        )

    def shard_frames_todo(self) -> int:
        """Frames still to write into shards."""
        return (0 if (self.train_shards / MANIFEST).is_file() else len(self.train_sequences) * self.frames) + (
            0 if (self.heldout_shards / MANIFEST).is_file() else len(self.heldout_sequences) * self.heldout_frames
        )


def have_sequence(root: Path, seq: str, frames: int) -> bool:
    try:
        return len(kitti.open_sequence(root, seq)) == frames
    except Exception:  # absent or half-written: generate it again
        return False


def claim_world(plan: DemoPlan) -> None:
    """Record the world's preset in ``plan.out/world.json``, or check that the folder's world has
    ``plan.preset`` (a folder with sequences and no record holds a ``tiny`` world, as every demo
    wrote before presets could be chosen): sequences of two presets never mix in one world."""
    marker = plan.out / WORLD_MARKER
    if marker.is_file():
        stored = json.loads(marker.read_text()).get("preset")
    else:
        stored = "tiny" if any(plan.kitti_root.glob("sequences/*")) else None
    if stored is not None and stored != plan.preset:
        raise DVLO4DError(
            f"{plan.out} holds a synthetic world of preset {stored!r}, not {plan.preset!r}: "
            "give another world folder (--world) for another preset"
        )
    if not marker.is_file():
        plan.out.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"preset": plan.preset}) + "\n")


def make_world(plan: DemoPlan, progress: bool = True) -> None:
    """Synthetic sequences (reused when already there); held-out ones from another seed."""
    from dvlo4d.data.synth import generate_dataset

    claim_world(plan)
    for seqs, frames, seed in (
        (plan.train_sequences, plan.frames, plan.seed),
        (plan.heldout_sequences, plan.heldout_frames, plan.seed + 1000),
    ):
        todo = [s for s in seqs if not have_sequence(plan.kitti_root, s, frames)]
        if todo:
            print(
                f"[demo] generating synthetic sequences {', '.join(todo)} ({frames} frames, seed {seed}, "
                f"preset {plan.preset})"
            )
            generate_dataset(
                plan.kitti_root, preset=plan.preset, sequences=tuple(todo), frames=frames, seed=seed, progress=progress
            )


def make_shards(plan: DemoPlan, clip_len: int) -> None:
    for out, seqs, kind in (
        (plan.train_shards, plan.train_sequences, "clips"),
        (plan.heldout_shards, plan.heldout_sequences, "sequences"),
    ):
        if not (out / MANIFEST).is_file():
            print(f"[demo] writing {kind} shards to {out}")
            write_shards(
                WriteConfig(str(plan.kitti_root), list(seqs), str(out), clip_len=clip_len, kind=kind), progress=False
            )


def training_mean_translation(plan: DemoPlan) -> np.ndarray:
    """Mean camera-0 relative translation of the training sequences: the step of the fair
    mean-velocity baseline (it never sees the held-out sequences)."""
    from dvlo4d.evaluation.trajectories import mean_relative_translation

    return np.mean(
        [mean_relative_translation(kitti.open_sequence(plan.kitti_root, s).poses) for s in plan.train_sequences], axis=0
    )
