"""The online figure of :mod:`dvlo4d.benchmarks.gpu_figures`: ms per frame of the
:class:`dvlo4d.odometry.Odometry` API (preprocessing, encoding each frame once, the memory carried
from frame to frame) of a fresh network on the first sequence of the world, in a child process."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from dvlo4d.benchmarks.gpu_figures.timing_world import world_overrides


def _online(config: str, overrides: list[str], device: str, root: str, frames: int) -> dict:
    """Child process: ms per frame of :class:`Odometry` (fresh network, memory carried)."""
    import numpy as np
    import torch

    from dvlo4d.config import load_config
    from dvlo4d.data import kitti
    from dvlo4d.odometry import Odometry
    from dvlo4d.training.lit import DVLO4DModule

    torch.manual_seed(0)
    cfg = load_config(config, overrides)
    odo = Odometry(DVLO4DModule(cfg).to(torch.device(device)))
    seq = kitti.open_sequence(Path(root), "00")
    n = min(frames, len(seq))
    data = [(seq.scan(i), seq.image(i)) for i in range(n)]
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for scan, image in data[:2]:  # warm-up (the first frame only encodes)
        odo.step(scan, image, seq.calib)
    odo.reset()
    times = []
    for scan, image in data:
        sync()
        t0 = time.perf_counter()
        odo.step(scan, image, seq.calib)
        sync()
        times.append(time.perf_counter() - t0)
    steady = times[1:]  # the first frame of a run only encodes
    return {
        "frames": n,
        "ms_per_frame": round(1e3 * float(np.mean(steady)), 2),
        "ms_per_frame_median": round(1e3 * float(np.median(steady)), 2),
        "first_frame_ms": round(1e3 * times[0], 2),
        "peak_mb": round(torch.cuda.max_memory_allocated() / 2**20, 1) if device.startswith("cuda") else None,
    }


def part_online(args: argparse.Namespace, world: dict) -> dict:
    import multiprocessing as mp

    overrides = [*args.overrides, *world_overrides(world)]
    with mp.get_context("spawn").Pool(1) as pool:
        res = pool.apply_async(_online, (args.config, overrides, args.device, world["kitti_root"], args.online_frames))
        return res.get(timeout=args.part_timeout)
