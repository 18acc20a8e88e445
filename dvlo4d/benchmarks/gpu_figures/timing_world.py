"""The synthetic world that the online timing and the fit of :mod:`dvlo4d.benchmarks.gpu_figures`
run on: sequences of ``--preset`` generated on this machine (one process each), their clip
shards, and the overrides that point a config at them."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path


def config(args: argparse.Namespace):
    """The experiment config with the command line's overrides."""
    from dvlo4d.config import load_config

    return load_config(args.config, list(args.overrides))


def _generate(job: tuple[str, str, str, int, int]) -> str:
    from dvlo4d.data.synth import generate_dataset

    root, preset, seq, frames, seed = job
    generate_dataset(root, preset=preset, sequences=(seq,), frames=frames, seed=seed)
    return seq


def part_world(args: argparse.Namespace, work: Path) -> dict:
    """Synthetic sequences 00.. (one process each) and their clip shards."""
    import multiprocessing as mp

    from dvlo4d.data.shards import WriteConfig, write_shards

    clip = int(config(args).data.clip_len)
    frames = args.frames or clip + 1
    seqs = [f"{i:02d}" for i in range(args.sequences)]
    root = work / "kitti"
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(min(len(seqs), os.cpu_count() or 1)) as pool:
        pool.map(_generate, [(str(root), args.preset, s, frames, 0) for s in seqs])
    world_s = time.perf_counter() - t0
    shards = work / "shards"
    t0 = time.perf_counter()
    write_shards(WriteConfig(str(root), seqs, str(shards / "train"), clip_len=min(clip, frames - 1)), progress=False)
    write_shards(
        WriteConfig(str(root), seqs[:1], str(shards / "val"), clip_len=min(clip, frames - 1), kind="sequences"),
        progress=False,
    )
    return {
        "preset": args.preset,
        "sequences": seqs,
        "frames": frames,
        "clip_len": min(clip, frames - 1),
        "world_s": round(world_s, 1),
        "shards_s": round(time.perf_counter() - t0, 1),
        "kitti_root": str(root),
        "train_shards": str(shards / "train"),
        "val_shards": str(shards / "val"),
    }


def world_overrides(world: dict) -> list[str]:
    """Config overrides that train, validate and test on the world of :func:`part_world`."""
    seqs = ",".join(world["sequences"])
    return [
        f"data.train_shards={world['train_shards']}",
        f"data.val_shards={world['val_shards']}",
        f"data.test_shards={world['val_shards']}",
        f"data.train_sequences=[{seqs}]",
        f"data.val_sequences=[{world['sequences'][0]}]",
        f"data.test_sequences=[{world['sequences'][0]}]",
        f"data.clip_len={world['clip_len']}",
    ]
