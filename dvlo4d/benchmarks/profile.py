"""``dvlo4d bench profile``: where the time of one training step and one online step goes.

For a config (its grid, images, levels and pose path), on the inputs of ``dvlo4d bench model``
(:func:`dvlo4d.benchmarks.model.synthetic_frames`), after ``--warmup`` untimed steps:

* ``train``: one training sub-clip step (T_s pairs: every frame encoded once, the pairs estimated
  in order with the memory carried, backward of the surrogate loss of ``bench model``, an Adam
  step) and ``infer``: one online step (a new frame encoded and paired with the cached previous
  one, no gradients), each with
  - ``ms``: the median of ``--iters`` plain runs (no profiler attached);
  - ``modules``: the forward time of each part of the network (the parts are disjoint), measured
    by hooks around the modules (point encoder per level ``encoder.points.<i>``, image
    encoder, fusion per level, the coarse embedding ``coarse`` (its cost volume included), per
    refinement level each of its blocks (cost volume, upsamplers, predictors and its pose step,
    ``refine.<i>.solver`` or the regression ``refine.<i>.head``), the Temporal
    Interaction and Update) with its share of the step; what no part holds (in training the
    backward pass and the optimizer) is the last line;
  - ``top_ops``: the operators with the most self time (``torch.profiler``), calls and share;
  - ``gflop``: the multiply-adds of matmuls and convolutions counted by
    ``torch.utils.flop_counter.FlopCounterMode`` (2 FLOPs each; gathers, indexing and elementwise
    work count 0), and ``gflops_per_s`` achieved over ``ms``;
  - ``compute_roof_fraction``: that rate over the machine's dense float32 matmul rate measured in
    the same process at the same thread count (``roof.matmul_gflops_per_s``);
  - ``gather_index_share``: the share of self time in gather / index / scatter operators, where
    the step is bound by memory traffic, not FLOPs (``roof.copy_gb_per_s``: a large tensor copy's
    rate at the same threads, the memory roof those operators meet).

The loss here is ``bench model``'s surrogate (a sum over every pose output), not the CAL: the
CAL's cost is a few small elementwise ops on the poses. Works on CPU and CUDA (CUDA times are
synchronised; the profiler then records CUDA kernels too).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from typing import Any

NAME = "profile"
HELP = "where the time of a training and an online step goes: modules, operators, FLOPs, roofs (JSON)"
EXAMPLES = (
    "dvlo4d bench profile --config conf/experiment/demo.yaml --threads 1",
    "dvlo4d bench profile --config conf/experiment/kitti_solver.yaml --threads 1 --batch-size 1",
    "dvlo4d bench profile --config conf/experiment/kitti_solver.yaml --device cuda --batch-size 8",
)
GATHER_OPS = ("gather", "index", "scatter", "take_along_dim", "embedding")  # memory-bound operators


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="conf/experiment/tiny.yaml", help="experiment YAML or packaged name")
    parser.add_argument("overrides", nargs="*", help="dotted key=value config overrides")
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, ...")
    parser.add_argument(
        "--batch-size", type=int, default=None, help="clips per training step (default: data.batch_size)"
    )
    parser.add_argument("--iters", type=int, default=3, help="timed runs of each step (median)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs of each step first")
    parser.add_argument("--top", type=int, default=12, help="operators listed by self time")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads, 0 = torch's own choice")


def module_groups(net) -> dict[str, Any]:
    """The parts of the network timed by hooks (module docstring), by qualified name."""
    wanted = {"encoder.image", "coarse"}
    for name, _ in net.named_children():
        if name not in ("encoder", "coarse", "refine"):
            wanted.add(name)  # the Temporal Interaction and Update, and anything added later
    modules = dict(net.named_modules())
    for name in modules:
        parts = name.split(".")
        if (parts[:2] in (["encoder", "points"], ["encoder", "fusion"]) and len(parts) == 3) or (
            parts[0] == "refine" and len(parts) == 3  # a level's cost volume, upsamplers, predictors, pose step
        ):
            wanted.add(name)
    return {name: modules[name] for name in sorted(wanted) if name in modules}


class ModuleTimer:
    """Forward seconds per module (inclusive), by pre/post hooks; CUDA work is synchronised."""

    def __init__(self, groups: dict[str, Any], sync) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._start: dict[str, list[float]] = defaultdict(list)
        self._handles = []
        self._sync = sync
        for name, module in groups.items():
            self._handles.append(module.register_forward_pre_hook(self._pre(name)))
            self._handles.append(module.register_forward_hook(self._post(name)))

    def _pre(self, name: str):
        def hook(*_: Any) -> None:
            self._sync()
            self._start[name].append(time.perf_counter())

        return hook

    def _post(self, name: str):
        def hook(*_: Any) -> None:
            self._sync()
            self.seconds[name] += time.perf_counter() - self._start[name].pop()
            self.calls[name] += 1

        return hook

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def roofs(device, seconds: float = 0.5) -> dict[str, float]:
    """Dense float32 matmul GFLOP/s and tensor-copy GB/s of this device at the current threads,
    each from repeated runs of a fixed size until ``seconds`` of work were timed."""
    import torch

    def rate(fn, work: float) -> float:
        fn()  # warm
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            elapsed = time.perf_counter() - t0
            if elapsed >= seconds and n >= 3:
                return n * work / elapsed

    a = torch.randn(1024, 1024, device=device)
    b = torch.randn(1024, 1024, device=device)
    src = torch.randn(32 * 2**20 // 4, device=device)  # 32 MiB
    dst = torch.empty_like(src)
    return {
        "matmul_gflops_per_s": rate(lambda: a @ b, 2 * 1024**3 / 1e9),
        "copy_gb_per_s": rate(lambda: dst.copy_(src), 2 * src.numel() * 4 / 1e9),  # read + write
    }


def self_cpu_times(events) -> dict[str, tuple[float, int]]:
    """``{operator: (self CPU time in us, calls)}`` of a profile's kineto events (the CPU ones,
    asynchronous ones left out), operators with no self time dropped: an event's self time is its
    duration less its direct children's (the events it encloses on its thread); an event that is
    the only child of one of the same name is part of that call (as the profiler's event list
    merges them, ``EventList._remove_dup_nodes``).

    What ``torch.profiler.profile.key_averages()`` gives as ``self_cpu_time_total`` and ``count``,
    without building a ``FunctionEvent`` per event in Python: that takes ~10 s for one training
    step of the tiny network on a 2-core CPU, this ~1 s."""
    import torch

    by_thread: dict[int, list[tuple[int, int, str]]] = defaultdict(list)
    for e in events:
        if e.device_type() == torch.autograd.DeviceType.CPU and not e.is_async():
            by_thread[e.start_thread_id()].append((e.start_ns(), -e.duration_ns(), e.name()))
    self_ns: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    for spans in by_thread.values():
        spans.sort()  # by start, the longer (enclosing) of two that start together first
        parent = [-1] * len(spans)
        children = [0] * len(spans)
        stack: list[tuple[int, int]] = []  # (end, index) of the open enclosing events
        for i, (start, neg_duration, name) in enumerate(spans):
            while stack and stack[-1][0] <= start:
                stack.pop()
            if stack:
                parent[i] = stack[-1][1]
                children[parent[i]] += 1
                self_ns[spans[parent[i]][2]] += neg_duration  # the parent loses this child's duration
            self_ns[name] -= neg_duration
            stack.append((start - neg_duration, i))
        for i, (_, _, name) in enumerate(spans):
            p = parent[i]
            calls[name] += not (p >= 0 and children[p] == 1 and spans[p][2] == name)
    return {name: (ns / 1e3, calls[name]) for name, ns in self_ns.items() if ns > 0}


def profile_step(step, net, device, iters: int, warmup: int, top: int, backward: bool) -> dict[str, Any]:
    """The figures of one kind of step (module docstring); ``step()`` runs it once."""
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    from dvlo4d.benchmarks.model import _sync

    def sync() -> None:
        _sync(device)

    for _ in range(warmup):
        step()
    times = []
    for _ in range(iters):
        sync()
        t0 = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - t0)
    ms = 1e3 * statistics.median(times)
    timer = ModuleTimer(module_groups(net), sync)
    sync()
    t0 = time.perf_counter()
    try:
        step()
        sync()
    finally:
        timer.remove()
    hooked_ms = 1e3 * (time.perf_counter() - t0)
    modules = [
        {"module": name, "ms": round(1e3 * s, 3), "calls": timer.calls[name], "share": round(1e3 * s / hooked_ms, 4)}
        for name, s in sorted(timer.seconds.items(), key=lambda kv: -kv[1])
    ]
    rest = hooked_ms - 1e3 * sum(timer.seconds.values())  # the timed parts are disjoint (module_groups)
    modules.append(
        {
            "module": "backward, optimizer and the rest" if backward else "the rest (pose composition, glue)",
            "ms": round(rest, 3),
            "calls": 1,
            "share": round(rest / hooked_ms, 4),
        }
    )
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        step()
        sync()
    ops = self_cpu_times(prof.profiler.kineto_results.events())
    total_us = sum(us for us, _ in ops.values()) or 1.0
    top_ops = [
        {"op": name, "self_ms": round(us / 1e3, 3), "calls": calls, "share": round(us / total_us, 4)}
        for name, (us, calls) in sorted(ops.items(), key=lambda kv: -kv[1][0])[:top]
    ]
    gather_us = sum(us for name, (us, _) in ops.items() if any(g in name for g in GATHER_OPS))
    counter = FlopCounterMode(display=False)
    with counter:
        step()
    gflop = counter.get_total_flops() / 1e9
    return {
        "ms": round(ms, 3),
        "ms_with_hooks": round(hooked_ms, 3),
        "modules": modules,
        "top_ops": top_ops,
        "gather_index_share": round(gather_us / total_us, 4),
        "gflop": round(gflop, 4),
        "gflops_per_s": round(gflop / (ms / 1e3), 3),
        "includes_backward": backward,
    }


def run(args: argparse.Namespace) -> dict:
    import torch

    from dvlo4d.benchmarks.model import _build, _sizes, sub_clip_step, synthetic_frames
    from dvlo4d.runtime.allocator import allocator_setting

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg, net, device = _build(args.config, args.overrides, False, args.device)
    H, W, h, w = _sizes(cfg)
    batch = args.batch_size or int(cfg.data.batch_size)
    T = int(cfg.data.sub_clip_len)
    cams = int(cfg.model.num_cameras)
    train_data = [f.to(device) for f in synthetic_frames(T + 1, batch, H, W, h, w, cameras=cams)]
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    net.train()
    train = profile_step(
        lambda: sub_clip_step(net, opt, train_data, batch, device), net, device, args.iters, args.warmup, args.top, True
    )
    net.eval()
    frames = [f.to(device) for f in synthetic_frames(2, 1, H, W, h, w, seed=1, cameras=cams)]
    with torch.no_grad():
        prev, memory = net.encode(frames[0]), net.init_memory(1, device)

    def online() -> None:
        with torch.no_grad():
            net.estimate(prev, net.encode(frames[1]), memory)

    infer = profile_step(online, net, device, args.iters, args.warmup, args.top, False)
    roof = roofs(device)
    for part in (train, infer):
        part["compute_roof_fraction"] = round(part["gflops_per_s"] / roof["matmul_gflops_per_s"], 4)
    cuda = device.type == "cuda"
    return {
        "benchmark": NAME,
        "config": args.config,
        "overrides": list(args.overrides),
        "device": torch.cuda.get_device_name(device) if cuda else f"cpu ({torch.get_num_threads()} threads)",
        "grid": [H, W],
        "image": [h, w],
        "batch": batch,
        "sub_clip_len": T,
        "pose_solver": cfg.model.pose_solver,
        "allocator": allocator_setting(),
        "roof": {k: round(v, 3) for k, v in roof.items()},
        "train": train,
        "infer": infer,
    }
