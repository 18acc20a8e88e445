"""``dvlo4d bench model``: DVLO4D size, speed and peak memory for one config.

Figures (JSON):

* ``parameters``;
* ``infer_ms_per_pair``: evaluation mode, memory carried from frame to frame, each new frame
  encoded once and paired with the cached encoding of the previous one (the online case);
  ``infer_forward_ms_per_pair``: the same through ``forward`` (both frames encoded);
* ``train_ms_per_sub_clip``: training mode, a sub-clip of T_s pairs (T_s + 1 frames encoded
  once each), forward, backward of a surrogate loss over every output and an Adam step, per
  batch size and with/without activation checkpointing;
* ``train_peak_mb``: peak memory of that training step. On CUDA ``torch.cuda.max_memory_allocated``
  minus what was allocated before the step (model, inputs); on CPU the peak-RSS increase
  (``resource.getrusage`` ``ru_maxrss`` minus the RSS before the step) of a fresh child
  process per measurement, so earlier measurements cannot hide it; it also counts one-time costs
  of the first step (library code, allocator pools), which the per-clip slope cancels. ``per_clip_mb`` is the
  increase from the smallest to the largest batch per added clip, and ``batch_8_estimate_mb``
  extrapolates to the paper's batch of 8 clips.
* ``--precision 32-true bf16-mixed``: every training measurement per precision, the mixed ones
  under ``torch.autocast`` as Lightning's ``bf16-mixed``/``16-mixed`` run it (the geometry stays
  float32: dvlo4d/model/precision.py); ``precision_ratios`` gives each one's ms and peak memory
  over float32's, measured in the same run.

Inputs are synthetic (a walled street seen by a 64-beam-like LiDAR and the KITTI image_2
camera), sized by the config's data section (grid_h, grid_w, image_h, image_w).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dvlo4d.model.frame_inputs import FrameInputs

NAME = "model"
HELP = "DVLO4D parameters, inference/training speed and peak memory (JSON)"
EXAMPLES = (
    "dvlo4d bench model --config conf/experiment/tiny.yaml --threads 1",
    "dvlo4d bench model --config conf/experiment/kitti_paper.yaml --threads 1 --batch-size 1",
    "dvlo4d bench model --config conf/experiment/kitti_paper.yaml --device cuda --batch-size 1 8",
    "dvlo4d bench model --config conf/experiment/kitti_paper.yaml --device cuda --precision 32-true bf16-mixed",
)
PRECISIONS = {"32-true": None, "bf16-mixed": "bfloat16", "16-mixed": "float16"}  # trainer.precision -> autocast dtype

# KITTI odometry image_2 projection and velodyne->cam0 of sequences 04-10 (calib.txt)
_P2 = [[707.0912, 0.0, 601.8873, 46.88783], [0.0, 707.0912, 183.1104, 0.1178601], [0.0, 0.0, 1.0, 0.006203223]]
_TR = [
    [-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03],
    [-6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02],
    [9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01],
    [0.0, 0.0, 0.0, 1.0],
]
_GB24 = 24 * 1024


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="conf/experiment/tiny.yaml", help="experiment YAML")
    parser.add_argument("overrides", nargs="*", help="dotted key=value config overrides, e.g. data.grid_h=16")
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, ...")
    parser.add_argument(
        "--batch-size",
        dest="batch_sizes",
        metavar="N",
        type=int,
        nargs="+",
        default=[1, 2],
        help="training batch sizes to measure, clips per batch (one or more)",
    )
    parser.add_argument("--sub-clip-len", type=int, default=None, help="T_s (default: data.sub_clip_len)")
    parser.add_argument("--frames", type=int, default=5, help="frames of the inference run")
    parser.add_argument("--iters", type=int, default=3, help="timed training steps per measurement (median)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed training steps first")
    parser.add_argument(
        "--checkpointing",
        choices=["off", "on", "both"],
        default="both",
        help="activation checkpointing settings to measure",
    )
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads, 0 = torch's own choice")
    parser.add_argument(
        "--precision",
        nargs="+",
        choices=sorted(PRECISIONS),
        default=["32-true"],
        help="trainer.precision settings of the training measurements (16-mixed: CUDA only)",
    )


def synthetic_frames(
    n: int, B: int, H: int, W: int, h: int, w: int, seed: int = 0, cameras: int = 1
) -> list[FrameInputs]:
    """``n`` frames (grid (B, 3, H, W), image (B, N_c, 3, h, w), lidar_to_image (B, N_c, 3, 4),
    image_size (B, N_c, 2)): a street with walls at +-7 m and a ground 1.73 m below, driven along
    +x at 0.8 m per frame, 15 % of the pixels dropped; camera k is KITTI's image_2 turned by
    2 pi k / N_c about the vertical axis (a ring)."""
    import torch

    from dvlo4d.model.frame_inputs import FrameInputs

    g = torch.Generator().manual_seed(seed)
    el = torch.deg2rad(torch.linspace(2.0, -24.8, H))
    az = math.pi - (torch.arange(W) + 0.5) * 2 * math.pi / W
    d = torch.stack([el.cos()[:, None] * az.cos(), el.cos()[:, None] * az.sin(), el.sin()[:, None].expand(H, W)], 0)
    r = torch.minimum(7.0 / d[1].abs().clamp_min(1e-3), 1.73 / (-d[2]).clamp_min(1e-3)).clamp_max(25.0)
    l2i = (
        torch.diag(torch.tensor([w / 1296, h / 384, 1.0])).double()
        @ torch.tensor(_P2).double()
        @ torch.tensor(_TR).double()
    )
    ring = []
    for k in range(cameras):
        c, s = math.cos(2 * math.pi * k / cameras), math.sin(2 * math.pi * k / cameras)
        yaw = torch.tensor([[c, s, 0, 0], [-s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
        ring.append(l2i @ yaw)
    l2i = torch.stack(ring).float().expand(B, cameras, 3, 4).contiguous()
    size = torch.tensor([min(h, 370), min(w, 1226)]).expand(B, cameras, 2).contiguous()
    frames = []
    for _ in range(n):
        rr = r + 0.05 * torch.rand(B, H, W, generator=g)
        xyz = d[None] * rr[:, None]
        drop = (torch.rand(B, 1, H, W, generator=g) < 0.15).expand(B, 3, H, W)
        grid = torch.where(drop, torch.zeros_like(xyz), xyz)
        frames.append(FrameInputs(grid, torch.randn(B, cameras, 3, h, w, generator=g), l2i, size))
    return frames


def _sizes(cfg) -> tuple[int, int, int, int]:
    return cfg.data.grid_h, cfg.data.grid_w, cfg.data.image_h, cfg.data.image_w


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _surrogate_loss(outputs) -> Any:
    """Sum over every pose output of every pair (the loss module is not the network's)."""
    total = 0.0
    for out in outputs:
        total = total + sum(q.sum() + t.sum() for q, t in zip(out.q, out.t)) + out.q_re.sum() + out.t_re.sum()
    return total


def online_seconds_per_pair(net, data: list[tuple], device) -> float:
    """Seconds per frame pair of the online path (``dvlo4d evaluate``, :class:`dvlo4d.Odometry`):
    evaluation mode, no gradients, batch 1, each frame of ``data`` encoded once and paired with
    the previous one, the memory carried. The first frame's encoding is not timed."""
    import torch

    with torch.no_grad():
        mem = net.init_memory(1, device)
        prev = net.encode(data[0])
        _sync(device)
        t0 = time.perf_counter()
        for f in data[1:]:
            cur = net.encode(f)
            mem = net.estimate(prev, cur, mem).memory
            prev = cur
        _sync(device)
    return (time.perf_counter() - t0) / (len(data) - 1)


def sub_clip_step(net, opt, data: list[tuple], batch: int, device, dtype: str | None = None) -> None:
    """One training step on a sub-clip of ``batch`` clips: every frame encoded once, the pairs
    estimated in order with the memory carried, the mean :func:`_surrogate_loss` per pair
    back-propagated, an optimizer step; under ``torch.autocast`` to ``dtype`` (None: float32)."""
    import torch

    with torch.autocast(device.type, dtype=getattr(torch, dtype or "float32"), enabled=dtype is not None):
        encodings = [net.encode(f) for f in data]  # each frame of the sub-clip once
        mem = net.init_memory(batch, device)
        outputs = []
        for prev, cur in zip(encodings[:-1], encodings[1:]):
            out = net.estimate(prev, cur, mem)
            mem = out.memory
            outputs.append(out)
    opt.zero_grad(set_to_none=True)
    (_surrogate_loss(outputs) / len(outputs)).backward()
    opt.step()


def _build(config: str, overrides: list[str], checkpointing: bool, device_name: str):
    import torch

    from dvlo4d.config import load_config
    from dvlo4d.model.network import DVLO4D

    cfg = load_config(config, [*overrides, f"model.activation_checkpointing={checkpointing}"])
    torch.manual_seed(0)
    device = torch.device(device_name)
    return cfg, DVLO4D(cfg.model).to(device), device


def measure_inference(config: str, overrides: list[str], device_name: str, frames: int) -> dict[str, float]:
    """Evaluation-mode ms per frame pair, online (encode each frame once) and via forward()."""
    import torch

    cfg, net, device = _build(config, overrides, False, device_name)
    net.eval()
    H, W, h, w = _sizes(cfg)
    data = [f.to(device) for f in synthetic_frames(frames + 1, 1, H, W, h, w, cameras=cfg.model.num_cameras)]
    with torch.no_grad():
        mem = net.init_memory(1, device)
        prev = net.encode(data[0])
        for _ in range(2):  # warm-up
            net.estimate(prev, net.encode(data[1]), mem)
    online = online_seconds_per_pair(net, data, device)
    with torch.no_grad():
        mem = net.init_memory(1, device)
        t0 = time.perf_counter()
        for a, b in zip(data[:-1], data[1:]):
            mem = net(a, b, mem).memory
        _sync(device)
        full = (time.perf_counter() - t0) / frames
    return {"infer_ms_per_pair": 1e3 * online, "infer_forward_ms_per_pair": 1e3 * full}


def measure_training(
    config: str,
    overrides: list[str],
    device_name: str,
    batch: int,
    sub_clip_len: int,
    iters: int,
    warmup: int,
    checkpointing: bool,
    threads: int = 0,
    precision: str = "32-true",
) -> dict[str, float]:
    """One measurement: ms per training sub-clip and its peak memory (see the module doc)."""
    import resource

    import torch

    if threads:
        torch.set_num_threads(threads)

    cfg, net, device = _build(config, overrides, checkpointing, device_name)
    net.train()
    H, W, h, w = _sizes(cfg)
    data = [f.to(device) for f in synthetic_frames(sub_clip_len + 1, batch, H, W, h, w, cameras=cfg.model.num_cameras)]
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)

    dtype = PRECISIONS[precision]

    def step() -> None:
        sub_clip_step(net, opt, data, batch, device, dtype)

    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
    else:
        with open("/proc/self/statm") as fh:
            base = int(fh.read().split()[1]) * resource.getpagesize()
    for _ in range(warmup):  # also creates the gradients and the Adam state, part of the peak
        step()
    times = []
    for _ in range(iters):
        _sync(device)
        t0 = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * statistics.median(times)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) - base
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    return {"train_ms_per_sub_clip": ms, "train_peak_mb": peak / 2**20}


def _in_child(fn, *args):
    """Run ``fn(*args)`` in a fresh process (clean peak RSS on CPU) with the allocator setting of
    a ``dvlo4d`` command (:mod:`dvlo4d.runtime.allocator`) where this process has it."""
    import multiprocessing as mp

    from dvlo4d.runtime.allocator import allocator_setting, retain_freed_memory

    setup = retain_freed_memory if allocator_setting()["retain_freed_memory"] else None
    with mp.get_context("spawn").Pool(1, initializer=setup, maxtasksperchild=1) as pool:
        return pool.apply(fn, args)


def run(args: argparse.Namespace) -> dict:
    import torch

    from dvlo4d.config import load_config
    from dvlo4d.model.network import DVLO4D
    from dvlo4d.runtime.allocator import allocator_setting

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.overrides)
    n_params = sum(p.numel() for p in DVLO4D(cfg.model).parameters())
    sub_clip = args.sub_clip_len or cfg.data.sub_clip_len
    cuda = args.device.startswith("cuda")
    if "16-mixed" in args.precision and not cuda:
        raise SystemExit("bench model: --precision 16-mixed needs a CUDA device (float16 autocast)")
    result: dict[str, Any] = {
        "config": args.config,
        "overrides": list(args.overrides),
        "device": torch.cuda.get_device_name(args.device) if cuda else f"cpu ({torch.get_num_threads()} threads)",
        "grid": [cfg.data.grid_h, cfg.data.grid_w],
        "image": [cfg.data.image_h, cfg.data.image_w],
        "cameras": cfg.model.num_cameras,
        "parameters": n_params,
        "sub_clip_len": sub_clip,
        "allocator": allocator_setting(),
        "memory_measure": "cuda max_memory_allocated - allocated before the step"
        if cuda
        else "CPU peak RSS increase during the step (ru_maxrss, fresh process per measurement)",
    }
    result.update(measure_inference(args.config, args.overrides, args.device, args.frames))
    settings = {"off": [False], "on": [True], "both": [False, True]}[args.checkpointing]
    training = []
    for precision in args.precision:
        for ckpt in settings:
            rows = []
            for batch in sorted(args.batch_sizes):
                call = (
                    measure_training,
                    args.config,
                    args.overrides,
                    args.device,
                    batch,
                    sub_clip,
                    args.iters,
                    args.warmup,
                    ckpt,
                    args.threads,
                    precision,
                )
                rows.append({"batch": batch, **(measure_training(*call[1:]) if cuda else _in_child(*call))})
            training.append(_training_entry(precision, ckpt, rows))
    result["training"] = training
    result["precision_ratios"] = precision_ratios(training)
    return result


def precision_ratios(training: list[dict]) -> list[dict]:
    """Per mixed precision, batch and checkpointing setting: ms and peak memory over float32's."""
    base = {
        (e["activation_checkpointing"], r["batch"]): r
        for e in training
        if e["precision"] == "32-true"
        for r in e["runs"]
    }
    out = []
    for e in training:
        for r in e["runs"]:
            ref = base.get((e["activation_checkpointing"], r["batch"]))
            if e["precision"] != "32-true" and ref is not None:
                out.append(
                    {
                        "precision": e["precision"],
                        "activation_checkpointing": e["activation_checkpointing"],
                        "batch": r["batch"],
                        "ms_ratio": r["train_ms_per_sub_clip"] / ref["train_ms_per_sub_clip"],
                        "peak_mb_ratio": r["train_peak_mb"] / ref["train_peak_mb"]
                        if ref["train_peak_mb"] > 0
                        else None,
                    }
                )
    return out


def _training_entry(precision: str, ckpt: bool, rows: list[dict]) -> dict[str, Any]:
    """One precision x checkpointing setting: its runs and the per-clip memory slope."""
    entry: dict[str, Any] = {"precision": precision, "activation_checkpointing": ckpt, "runs": rows}
    if len(rows) > 1:
        lo, hi = rows[0], rows[-1]
        per_clip = (hi["train_peak_mb"] - lo["train_peak_mb"]) / (hi["batch"] - lo["batch"])
        est8 = lo["train_peak_mb"] + (8 - lo["batch"]) * per_clip
        entry.update(per_clip_mb=per_clip, batch_8_estimate_mb=est8, batch_8_fits_24gb=bool(est8 < _GB24))
    return entry
