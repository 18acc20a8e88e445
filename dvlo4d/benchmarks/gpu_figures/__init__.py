"""``dvlo4d bench gpu-figures``: the paper network's GPU figures in one JSON, in minutes.

Run by ``scripts/gpu_figures.sh`` on a machine with a CUDA device; every part runs in a child
process of its own (a clean memory peak; one failing part, e.g. out of memory, is recorded and
the others still run) and the JSON is rewritten after each part, so a run cut short still says
what it measured:

1. ``model``: ``dvlo4d bench model`` of the config at each ``--batch-size`` and ``--precision``
   (ms per training sub-clip step of T_s pairs and its peak memory; the online inference ms per
   pair with the memory carried from frame to frame). ``--precision`` is passed to ``dvlo4d bench
   model`` only when its ``--help`` offers it (``precision_option``); otherwise float32 only.
2. ``grouping``: ``dvlo4d bench grouping`` on the device.
3. ``world``: a synthetic world of ``--preset`` (``kitti``, the default: 64 beams, 1241 x 376
   images) written on this machine, one sequence per process, and its clip shards
   (``data.clip_len`` pairs per clip).
4. ``online``: the :class:`dvlo4d.odometry.Odometry` API (preprocessing, encoding each frame once,
   the memory carried) of a fresh network on one of those sequences, ms per frame.
5. ``fit``: ``dvlo4d fit`` of the config on those shards for ``--fit-seconds``
   (``trainer.max_time``; Lightning's validation off), with :class:`LoaderWait`: optimizer
   steps, sub-clip steps per second and the loader's wait fraction (the share of the training
   wall time the loop spent waiting for the next batch).

``--device cpu`` with a tiny config and world (``--config conf/experiment/tiny.yaml --preset
tiny``) runs every part in seconds; tests/research/test_gpu_figures_script.py does so.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from dvlo4d.benchmarks.gpu_figures.fit import part_fit
from dvlo4d.benchmarks.gpu_figures.network import part_grouping, part_model
from dvlo4d.benchmarks.gpu_figures.online import part_online
from dvlo4d.benchmarks.gpu_figures.timing_world import part_world
from dvlo4d.runtime.files import json_ready, write_json

NAME = "gpu-figures"
HELP = "the paper network on a GPU: bench model (batch x precision), grouping, online ms/frame, a short fit (JSON)"
EXAMPLES = (
    "dvlo4d bench gpu-figures --device cuda --out gpu_figures.json",
    "dvlo4d bench gpu-figures --device cpu --config conf/experiment/tiny.yaml --preset tiny --batch-size 1 "
    "--fit-seconds 10 --frames 9 --sequences 2 --out cpu_check.json",
)
FIT_OVERHEAD_S = 45.0  # a fit's start (imports, workers, first batch) and end beyond trainer.max_time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="conf/experiment/kitti_paper.yaml", help="experiment YAML")
    p.add_argument("--device", default="cuda", help="torch device: cuda, cuda:1, cpu (the check mode)")
    p.add_argument("--out", default="gpu_figures.json", help="the JSON written")
    p.add_argument("--work", default=None, help="folder for the world, shards and run (default: <out>.work)")
    p.add_argument(
        "--batch-size",
        dest="batch_sizes",
        type=int,
        nargs="+",
        default=[1, 2, 4, 8],
        help="training batch sizes of bench model",
    )
    p.add_argument(
        "--precision", nargs="+", default=["32-true", "bf16-mixed"], help="trainer.precision settings of bench model"
    )
    p.add_argument("--iters", type=int, default=3, help="bench model: timed training steps per measurement")
    p.add_argument("--warmup", type=int, default=2, help="bench model: untimed training steps first")
    p.add_argument("--infer-frames", type=int, default=10, help="bench model: frames of its inference run")
    p.add_argument("--threads", type=int, default=0, help="bench model/grouping: torch CPU threads (0: torch's choice)")
    p.add_argument(
        "--budget-s",
        type=float,
        default=450.0,
        help="seconds the whole run may take: the fit is shortened to end inside it",
    )
    p.add_argument("--preset", choices=("tiny", "kitti"), default="kitti", help="synthetic world of the fit")
    p.add_argument("--sequences", type=int, default=8, help="synthetic sequences of the fit, one process each")
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="frames per sequence (default: data.clip_len + 1, one clip per sequence)",
    )
    p.add_argument("--fit-seconds", type=float, default=120.0, help="trainer.max_time of the fit")
    p.add_argument("--online-frames", type=int, default=20, help="frames of the online odometry timing")
    p.add_argument("--part-timeout", type=float, default=300.0, help="seconds one part may take before it is killed")
    p.add_argument(
        "--skip", nargs="*", default=[], choices=("model", "grouping", "online", "fit"), help="parts to leave out"
    )
    p.add_argument("overrides", nargs="*", help="dotted key=value overrides of every part, e.g. data.num_workers=4")


def run(args: argparse.Namespace) -> dict:
    import torch

    out = Path(args.out)
    work = Path(args.work) if args.work else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        raise SystemExit("bench gpu-figures: no CUDA device here (use --device cpu for the check mode)")
    result: dict[str, Any] = {
        "benchmark": NAME,
        "config": args.config,
        "overrides": list(args.overrides),
        "device": args.device,
        "device_name": torch.cuda.get_device_name(args.device) if cuda else "cpu",
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "parts_s": {},
    }
    t_all = time.perf_counter()

    def part(name: str, fn, *a) -> Any:
        t0 = time.perf_counter()
        print(f"[gpu-figures] {name} ...", file=sys.stderr, flush=True)
        try:
            result[name] = fn(*a)
        except Exception as exc:  # one part failing must not lose the others
            result[name] = {"error": f"{type(exc).__name__}: {exc}"[-800:]}
        result["parts_s"][name] = round(time.perf_counter() - t0, 1)
        result["total_s"] = round(time.perf_counter() - t_all, 1)
        write_json(out, json_ready(result), indent=2)  # whole, so that a run cut short leaves a readable file
        print(f"[gpu-figures] {name}: {result['parts_s'][name]} s", file=sys.stderr, flush=True)
        return result[name]

    if "model" not in args.skip:
        part("model", part_model, args)
    if "grouping" not in args.skip:
        part("grouping", part_grouping, args)
    if {"online", "fit"} - set(args.skip):
        world = part("world", part_world, args, work)
        if "error" not in world:
            if "online" not in args.skip:
                part("online", part_online, args, world)
            if "fit" not in args.skip:
                left = args.budget_s - (time.perf_counter() - t_all) - FIT_OVERHEAD_S
                seconds = min(args.fit_seconds, left)
                if seconds < 1:
                    result["fit"] = {"skipped": f"no time left in --budget-s {args.budget_s:g}"}
                else:
                    part("fit", part_fit, args, world, work, seconds)
    result["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    write_json(out, json_ready(result), indent=2)
    return result
