"""``dvlo4d bench threads``: the network's speed per torch thread count, on a quiet or a loaded machine.

For each count of ``--threads`` (default 1 2) in the same process, rounds interleaved (1, 2, 1,
2, ...) so that a load that changes during the run hits every count alike:

* ``infer_ms_per_pair``: evaluation mode, batch 1, each frame encoded once and paired with the
  previous one, the memory carried (what ``dvlo4d evaluate``, the demo's held-out scoring and
  :class:`dvlo4d.Odometry` do), the median over the rounds;
* ``train_ms_per_sub_clip``: one training sub-clip of T_s pairs at ``--batch-size`` (default the
  config's ``data.batch_size``): forward, backward of a surrogate loss, an Adam step (median);
* ``infer_ratio`` / ``train_ratio``: those times over the 1-thread ones of the same run (> 1:
  slower than one thread).

``--load N`` starts N CPU-bound busy loops (nice 0) for the measurement and stops them after,
so "on a busy machine" can be reproduced; ``load`` reports them with the 1-minute load average
and the cores free at the start. ``rule`` gives what :mod:`dvlo4d.runtime.threads` chooses for both
phases at the load seen at the start. Inputs are synthetic (:func:`dvlo4d.benchmarks.model.synthetic_frames`),
sized by the config's data section.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time
from typing import Any

NAME = "threads"
HELP = "inference and training speed per torch thread count, optionally under added CPU load (JSON)"
EXAMPLES = (
    "dvlo4d bench threads                          # the demo's network, 1 vs 2 threads",
    "dvlo4d bench threads --load 2                 # with two busy loops beside it",
    "dvlo4d bench threads --config kitti_paper --threads 1 4 8 --frames 3 --no-train",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", default="demo", help="experiment config: a YAML path or a packaged name (default: demo)"
    )
    parser.add_argument("overrides", nargs="*", help="dotted key=value config overrides")
    parser.add_argument(
        "--threads",
        dest="counts",
        metavar="N",
        type=int,
        nargs="+",
        default=[1, 2],
        help="torch thread counts to compare (the first 1 is the baseline; 1 is added if absent)",
    )
    parser.add_argument("--frames", type=int, default=8, help="frame pairs per inference round")
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per thread count (median)")
    parser.add_argument(
        "--batch-size", type=int, default=None, help="training clips per batch (default: data.batch_size)"
    )
    parser.add_argument("--no-train", action="store_true", help="inference only")
    parser.add_argument("--load", type=int, default=0, help="CPU-bound busy loops to run beside the measurement")


def _spin() -> None:  # a CPU-bound loader
    while True:
        pass


def measure(cfg: Any, counts: list[int], frames: int, rounds: int, batch: int | None, train: bool) -> list[dict]:
    """Rows of the module docstring, one per thread count, the 1-thread row first."""
    import torch

    from dvlo4d.benchmarks.model import online_seconds_per_pair, sub_clip_step, synthetic_frames
    from dvlo4d.model.network import DVLO4D

    torch.manual_seed(0)
    device = torch.device("cpu")
    net = DVLO4D(cfg.model)
    d = cfg.data
    cams = int(cfg.model.num_cameras)
    infer_data = synthetic_frames(frames + 1, 1, d.grid_h, d.grid_w, d.image_h, d.image_w, cameras=cams)
    B = int(batch or d.batch_size)
    train_data = synthetic_frames(int(d.sub_clip_len) + 1, B, d.grid_h, d.grid_w, d.image_h, d.image_w, cameras=cams)
    opt = torch.optim.Adam(net.parameters(), lr=1e-5)
    times: dict[int, dict[str, list[float]]] = {n: {"infer": [], "train": []} for n in counts}
    before = torch.get_num_threads()
    try:
        for r in range(rounds + 1):  # round 0 warms up every count
            for n in counts:
                torch.set_num_threads(n)
                net.eval()
                infer = online_seconds_per_pair(net, infer_data, device)
                if r:
                    times[n]["infer"].append(infer)
                if train:
                    net.train()
                    t0 = time.perf_counter()
                    sub_clip_step(net, opt, train_data, B, device)
                    if r:
                        times[n]["train"].append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(before)
    rows = []
    for n in counts:
        row: dict[str, Any] = {"threads": n, "infer_ms_per_pair": 1e3 * statistics.median(times[n]["infer"])}
        if train:
            row["train_ms_per_sub_clip"] = 1e3 * statistics.median(times[n]["train"])
        rows.append(row)
    base = rows[0]
    for row in rows:
        row["infer_ratio"] = row["infer_ms_per_pair"] / base["infer_ms_per_pair"]
        if train:
            row["train_ratio"] = row["train_ms_per_sub_clip"] / base["train_ms_per_sub_clip"]
    return rows


def run(args: argparse.Namespace) -> dict:
    from dvlo4d.config import load_config
    from dvlo4d.runtime.threads import busy_cores, choose_threads, frame_work, usable_cores

    cfg = load_config(args.config, list(args.overrides))
    counts = [1] + [n for n in dict.fromkeys(args.counts) if n != 1]
    loaders = [mp.get_context("fork").Process(target=_spin, daemon=True) for _ in range(max(args.load, 0))]
    for p in loaders:
        p.start()
    try:
        if loaders:
            time.sleep(2.0)  # let them reach the scheduler before anything is timed
        busy = busy_cores() + len(loaders)  # the load average lags: the loaders counted at once
        work = frame_work(cfg.data, int(cfg.model.num_cameras))
        batch = int(args.batch_size or cfg.data.batch_size)
        rule = {
            "inference": choose_threads(work, busy=busy).threads,
            "training": choose_threads(work * batch, busy=busy).threads,
        }
        rows = measure(cfg, counts, args.frames, args.rounds, args.batch_size, not args.no_train)
    finally:
        for p in loaders:
            p.terminate()
        for p in loaders:
            p.join(5)
    return {
        "config": str(args.config),
        "overrides": list(args.overrides),
        "load": {
            "loaders": len(loaders),
            "loadavg_1min": round(os.getloadavg()[0], 2),
            "busy_cores_at_start": round(busy, 2),
            "usable_cores": usable_cores(),
        },
        "rule": rule,
        "frames": args.frames,
        "rounds": args.rounds,
        "batch_size": batch,
        "rows": rows,
    }
