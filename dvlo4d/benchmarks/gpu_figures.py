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
tiny``) runs every part in seconds; tests/test_gpu_figures_script.py does so.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from dvlo4d.runtime.files import json_ready, write_json

NAME = "gpu-figures"
HELP = "the paper network on a GPU: bench model (batch x precision), grouping, online ms/frame, a short fit (JSON)"
EXAMPLES = (
    "dvlo4d bench gpu-figures --device cuda --out gpu_figures.json",
    "dvlo4d bench gpu-figures --device cpu --config conf/experiment/tiny.yaml --preset tiny --batch-size 1 "
    "--fit-seconds 10 --frames 9 --sequences 2 --out cpu_check.json",
)
CLI = "import sys; from dvlo4d.cli import main; sys.exit(main())"  # python -c CLI ARGS: the dvlo4d command
WAIT_ENV = "DVLO4D_LOADER_WAIT_OUT"  # where LoaderWait writes its figures (set by this benchmark)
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


# ----------------------------------------------------------------------------- loader wait


def _loader_wait_class() -> type:
    """:class:`LoaderWait`, built on first use (Lightning is imported only then, not by every
    ``dvlo4d`` command that lists the benchmarks)."""
    import lightning as L

    class LoaderWait(L.Callback):
        """Lightning callback (``trainer.callbacks``): the time from one training batch's end to
        the next one's start (the loop fetching a batch: the loader wait) against the wall time
        from the first batch's start to the last one's end; writes ``{batches, optimizer_steps,
        train_s, wait_s, wait_fraction, first_batch_wait_s}`` to the file named by
        ``$DVLO4D_LOADER_WAIT_OUT`` when training ends. The first batch's own wait (worker
        start-up) is reported apart."""

        def __init__(self) -> None:
            self.epoch0 = self.first = self.last_end = self.end = None
            self.wait_s, self.batches, self.first_wait = 0.0, 0, 0.0

        def on_train_epoch_start(self, trainer: Any, module: Any) -> None:
            if self.epoch0 is None:
                self.epoch0 = time.perf_counter()

        def on_train_batch_start(self, trainer: Any, module: Any, batch: Any, batch_idx: int) -> None:
            now = time.perf_counter()
            if self.first is None:
                self.first, self.first_wait = now, now - (self.epoch0 or now)
            elif self.last_end is not None:
                self.wait_s += now - self.last_end

        def on_train_batch_end(self, trainer: Any, module: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
            self.batches += 1
            self.last_end = self.end = time.perf_counter()

        def on_train_end(self, trainer: Any, module: Any) -> None:
            path = os.environ.get(WAIT_ENV)
            if not path or self.first is None or not trainer.is_global_zero:
                return
            train_s = (self.end or time.perf_counter()) - self.first
            write_json(
                path,
                {
                    "batches": self.batches,
                    "optimizer_steps": int(trainer.global_step),
                    "train_s": round(train_s, 3),
                    "wait_s": round(self.wait_s, 3),
                    "wait_fraction": round(self.wait_s / train_s, 4) if train_s > 0 else None,
                    "first_batch_wait_s": round(self.first_wait, 3),
                },
                indent=None,
            )

    LoaderWait.__module__ = __name__
    LoaderWait.__qualname__ = "LoaderWait"
    return LoaderWait


def __getattr__(name: str) -> Any:
    if name == "LoaderWait":
        cls = globals()["LoaderWait"] = _loader_wait_class()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------- parts


def _dvlo4d(args: list[str], timeout: float, env: dict | None = None) -> tuple[int, str, str]:
    """Run ``dvlo4d ARGS`` with this Python: (status, stdout, stderr tail)."""
    try:
        proc = subprocess.run(
            [sys.executable, "-c", CLI, *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env={**os.environ, **(env or {})},
        )
    except subprocess.TimeoutExpired as exc:
        return (
            124,
            (exc.stdout or b"").decode() if isinstance(exc.stdout, bytes) else (exc.stdout or ""),
            f"timed out after {timeout:g} s",
        )
    return proc.returncode, proc.stdout, proc.stderr[-3000:]


def _json_of(stdout: str) -> Any:
    """The JSON object a ``dvlo4d bench`` printed (the last top-level ``{`` ... ``}``)."""
    start = stdout.find("\n{") + 1 if not stdout.startswith("{") else 0
    return json.loads(stdout[start:])


def precision_option() -> bool:
    """Whether ``dvlo4d bench model`` takes ``--precision`` (another option may be missing in old trees)."""
    status, out, _ = _dvlo4d(["bench", "model", "--help"], 120)
    return status == 0 and "--precision" in out


def part_model(args: argparse.Namespace) -> dict:
    """bench model per precision (all batch sizes in one call; per batch size when that call fails)."""
    has_precision = precision_option()
    precisions = args.precision if has_precision else ["32-true"]
    result: dict[str, Any] = {"precision_option": has_precision, "runs": []}
    base = [
        "bench",
        "model",
        "--config",
        args.config,
        "--device",
        args.device,
        "--checkpointing",
        "off",
        "--iters",
        str(args.iters),
        "--warmup",
        str(args.warmup),
        "--frames",
        str(args.infer_frames),
        "--threads",
        str(args.threads),
        *args.overrides,
    ]
    for precision in precisions:
        flag = ["--precision", precision] if has_precision else []
        status, out, err = _dvlo4d([*base, *flag, "--batch-size", *map(str, args.batch_sizes)], args.part_timeout)
        attempts = [(args.batch_sizes, status, out, err)]
        if status != 0 and len(args.batch_sizes) > 1:  # e.g. the largest batch ran out of memory
            attempts = [
                ([b], *_dvlo4d([*base, *flag, "--batch-size", str(b)], args.part_timeout)) for b in args.batch_sizes
            ]
        for batches, status, out, err in attempts:
            run = {"precision": precision, "batch_sizes": batches, "status": status}
            if status == 0:
                run["result"] = _json_of(out)
            else:
                run["error"] = err.strip().splitlines()[-1] if err.strip() else f"exit {status}"
            result["runs"].append(run)
    result["table"] = _model_table(result["runs"])
    return result


def _model_table(runs: list[dict]) -> list[dict]:
    """One row per (precision, batch) without activation checkpointing: ms per sub-clip step,
    peak MB and the online inference ms per pair of the same call."""
    rows = []
    for run in runs:
        res = run.get("result")
        if not res:
            rows.append({"precision": run["precision"], "batch_size": run["batch_sizes"], "error": run.get("error")})
            continue
        for entry in res.get("training", []):
            if entry.get("activation_checkpointing"):
                continue
            for r in entry.get("runs", []):
                rows.append(
                    {
                        "precision": entry.get("precision", run["precision"]),
                        "batch_size": r.get("batch"),
                        "train_ms_per_sub_clip": r.get("train_ms_per_sub_clip"),
                        "train_peak_mb": r.get("train_peak_mb"),
                        "infer_ms_per_pair": res.get("infer_ms_per_pair"),
                    }
                )
    return rows


def part_grouping(args: argparse.Namespace) -> dict:
    status, out, err = _dvlo4d(
        [
            "bench",
            "grouping",
            "--config",
            args.config,
            "--device",
            args.device,
            "--iters",
            "10",
            "--threads",
            str(args.threads),
            *args.overrides,
        ],
        args.part_timeout,
    )
    return _json_of(out) if status == 0 else {"status": status, "error": err.strip()[-500:]}


def _config(args: argparse.Namespace, extra: list[str]):
    from dvlo4d.config import load_config

    return load_config(args.config, [*args.overrides, *extra])


def _generate(job: tuple[str, str, str, int, int]) -> str:
    from dvlo4d.data.synth import generate_dataset

    root, preset, seq, frames, seed = job
    generate_dataset(root, preset=preset, sequences=(seq,), frames=frames, seed=seed)
    return seq


def part_world(args: argparse.Namespace, work: Path) -> dict:
    """Synthetic sequences 00.. (one process each) and their clip shards."""
    import multiprocessing as mp

    from dvlo4d.data.shards import WriteConfig, write_shards

    cfg = _config(args, [])
    clip = int(cfg.data.clip_len)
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

    overrides = [*args.overrides, *_world_overrides(world)]
    with mp.get_context("spawn").Pool(1) as pool:
        res = pool.apply_async(_online, (args.config, overrides, args.device, world["kitti_root"], args.online_frames))
        return res.get(timeout=args.part_timeout)


def _world_overrides(world: dict) -> list[str]:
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


def _hms(seconds: float) -> str:
    s = max(int(round(seconds)), 1)
    return f"00:{s // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def part_fit(args: argparse.Namespace, world: dict, work: Path, seconds: float) -> dict:
    """``dvlo4d fit`` for ``seconds`` (``trainer.max_time``) with :class:`LoaderWait`."""
    cfg = _config(args, [])
    accelerator = "cpu" if args.device == "cpu" else "gpu"
    wait = work / "loader_wait.json"
    wait.unlink(missing_ok=True)
    overrides = [
        *args.overrides,
        *_world_overrides(world),
        f"run.root={work / 'runs'}",
        "run.name=gpu_figures_fit",
        f"trainer.accelerator={accelerator}",
        "trainer.devices=1",
        "trainer.max_epochs=100000",
        f"trainer.max_time={_hms(seconds)}",
        "trainer.check_val_every_n_epoch=100000",
        "trainer.limit_val_batches=0",
        "trainer.enable_progress_bar=false",
        "trainer.log_every_n_steps=1",
        "trainer.checkpoint_every_n_steps=0",
        f"trainer.callbacks=[{__name__}:LoaderWait]",
    ]
    if args.device.startswith("cuda:"):
        overrides.append(f"trainer.devices=[{args.device.split(':')[1]}]")
    t0 = time.perf_counter()
    status, _, err = _dvlo4d(
        ["fit", "--config", args.config, *overrides], seconds + args.part_timeout, env={WAIT_ENV: str(wait)}
    )
    result: dict[str, Any] = {
        "status": status,
        "wall_s": round(time.perf_counter() - t0, 1),
        "max_time": _hms(seconds),
        "batch_size": int(cfg.data.batch_size),
        "global_batch_size": cfg.data.get("global_batch_size"),
        "sub_clip_len": int(cfg.data.sub_clip_len),
        "num_workers": int(cfg.data.num_workers),
        "precision": str(cfg.trainer.precision),
    }
    if wait.is_file():
        result.update(json.loads(wait.read_text()))
        if result.get("train_s"):
            result["batches_per_s"] = round(result["batches"] / result["train_s"], 4)
    if status != 0:
        result["error"] = err.strip()[-800:]
    return result


# ----------------------------------------------------------------------------- driver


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
