"""The world a curve is trained and scored in (``--preset``): the demo's tiny world or a
KITTI-size one (generated on first use), loaded as training and validation sequences.

``tiny`` is the demo's world (``--world demo_world``, sequences 00-03, validation sequence 32 of
seed 2000); ``kitti`` has training sequences 00-03 of ``--frames`` frames (seed 0) and the
validation sequences of ``--validation-sequences`` (seed 2000) under ``--world``, read lazily.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dvlo4d.benchmarks.registration.frames import Sequence, load_sequence

PRESETS = ("tiny", "kitti")
KITTI_TRAIN, KITTI_VALIDATION_SEED = ["00", "01", "02", "03"], 2000
# validation sequences of the kitti preset (seed 2000) and their frames: 32 (boulevard) varies its
# speed on a straight road, 33 (urban) turns (|yaw| > 0.5 deg in 15 % of its pairs); pairs are drawn
# from both, so that forward motion and yaw both have a spread to correlate with
KITTI_VALIDATION = ["32:100", "33:120"]


def parse_validation(entries: list[str]) -> dict[str, int]:
    """``["32:100", ...]`` -> ``{"32": 100, ...}``."""
    out = {}
    for entry in entries:
        seq, _, frames = str(entry).partition(":")
        if not seq or not frames.isdigit() or int(frames) < 2:
            raise SystemExit(
                f"bench registration --validation-sequences: expected ID:FRAMES (frames >= 2), got {entry!r}"
            )
        out[seq] = int(frames)
    return out


def kitti_world(
    root: Path,
    frames: int,
    progress: bool = False,
    train: list[str] | None = None,
    validation: dict[str, int] | None = None,
) -> Path:
    """The KITTI-size world of ``--preset kitti`` under ``root`` (``root/kitti``): training sequences
    ``train`` (default 00-03) of ``frames`` frames (seed 0) and validation sequence 32 (seed 2000),
    generated when missing. Returns the KITTI root."""
    from dvlo4d.data.synth import generate_dataset
    from dvlo4d.demo.plan import have_sequence

    kitti_root = root / "kitti"
    jobs = [(train or KITTI_TRAIN, frames, 0)]
    jobs += [([seq], n, KITTI_VALIDATION_SEED) for seq, n in (validation or parse_validation(KITTI_VALIDATION)).items()]
    for seqs, n, seed in jobs:
        todo = [s for s in seqs if not have_sequence(kitti_root, s, n)]
        if todo:
            print(
                f"[bench registration] generating kitti-preset sequences {', '.join(todo)} ({n} frames, seed {seed})",
                file=sys.stderr,
                flush=True,
            )
            generate_dataset(kitti_root, preset="kitti", sequences=tuple(todo), frames=n, seed=seed, progress=progress)
    return kitti_root


def load_world(args: argparse.Namespace) -> tuple[Any, list[Sequence], list[Sequence], Any]:
    """(cfg, training sequences, validation sequences, config path) of the chosen preset; torch's
    threads set to ``--threads`` (default ``trainer.cpu_threads``)."""
    from dvlo4d.benchmarks.learning import VALIDATION_SEQUENCES, heldout_set
    from dvlo4d.demo import DEMO_CONFIG, DemoPlan, demo_config, make_world

    config = args.config or DEMO_CONFIG
    if args.preset == "tiny":
        plan = DemoPlan(Path(args.world), seed=0)
        cfg = demo_config(plan, False, list(args.overrides), config=config)
        make_world(plan, progress=False)
        heldout_set(plan, "validation", progress=False)  # generates the validation world on first use
        train = [load_sequence(plan.kitti_root, s, cfg) for s in plan.train_sequences]
        val = [load_sequence(plan.kitti_root, VALIDATION_SEQUENCES[0], cfg)]
    else:
        from dvlo4d.config import load_config

        cfg = load_config(config, list(args.overrides))
        root = kitti_world(
            Path(args.world),
            args.frames,
            train=list(args.train_sequences),
            validation=parse_validation(args.validation_sequences),
        )
        train = [load_sequence(root, s, cfg, lazy=True) for s in args.train_sequences]
        val = [load_sequence(root, s, cfg, lazy=True) for s in parse_validation(args.validation_sequences)]
    _set_threads(args.threads or cfg.trainer.cpu_threads)
    return cfg, train, val, config


def _set_threads(n: Any) -> None:
    """torch intra-op threads: ``n`` > 0, else torch's own choice (``trainer.cpu_threads: 0``)."""
    import torch

    if int(n or 0) > 0:
        torch.set_num_threads(int(n))
