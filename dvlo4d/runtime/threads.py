"""How many torch threads a CPU phase uses: the one rule of the project.

Every CPU path (``dvlo4d demo``, ``dvlo4d fit`` on a CPU, ``dvlo4d evaluate``, the online API
:class:`dvlo4d.Odometry`, the benchmarks) asks :func:`choose_threads`; an explicit count
(``trainer.cpu_threads=N``, ``--threads N``, ``threads=N``, or ``OMP_NUM_THREADS`` in the
environment) always wins. The rule (0 = "use the rule"):

    work     = (LiDAR grid cells + image pixels of one frame) x frames forwarded together
               (the batch: B clips in training, 1 in evaluation and online)
    wanted   = clamp(work // WORK_PER_THREAD, 1, usable)      (WORK_PER_THREAD = 65,536)
    usable   = len(os.sched_getaffinity(0))                    (the cores this process may run on)
    busy     = 1-minute load average - this process's own share of it (its CPU time over its
               age, at most the last minute)
    free     = clamp(usable - round(busy), 1, usable) // ranks (CPU DDP ranks on this machine)
    threads  = max(1, min(wanted, free))

So a tiny model (the demo's 16 x 256 grid and 64 x 192 image: 16,384 per frame) evaluates on one
thread; it trains a batch of 8 on two threads of a quiet 2-core machine and on one thread when
other jobs keep a core busy. The paper's 64 x 1800 grid and 384 x 1296 image (612,864 per frame)
wants 9 threads at batch 1, bounded by the free cores. Why: a tiny network runs thousands of
small ops per pair; with more threads than free cores every op waits at its thread barrier for a
thread the scheduler has parked behind another job (measured on 2 busy cores: 8-40x slower
inference with 2 threads than with 1; ``dvlo4d bench threads`` measures a machine).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

WORK_PER_THREAD = 65_536  # grid cells + image pixels forwarded per extra thread worth having


@dataclass(frozen=True)
class ThreadChoice:
    """A thread count and why."""

    threads: int
    reason: str  # "rule", "requested", "OMP_NUM_THREADS"
    usable: int = 0
    busy: float = 0.0  # other processes' load on the machine (cores)
    free: int = 0
    wanted: int = 0  # what the work alone would use

    def line(self) -> str:
        if self.reason != "rule":
            return f"torch threads: {self.threads} ({self.reason})"
        return (
            f"torch threads: {self.threads} (dvlo4d/runtime/threads.py rule: the model's work wants {self.wanted}, "
            f"{self.free} of {self.usable} cores free at load {self.busy:.1f}; override with "
            f"trainer.cpu_threads / --threads)"
        )


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask; all CPUs where that is unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def own_load(clock: Callable[[], float] = time.time) -> float:
    """This process's share of the 1-minute load average: its CPU seconds over its age (the age
    counted as at least a minute, as the average reaches back about that far). 0 where
    ``/proc`` is not there."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
    except (OSError, IndexError, ValueError):
        return 0.0
    ticks = os.sysconf("SC_CLK_TCK")
    cpu_s = (int(fields[11]) + int(fields[12])) / ticks  # utime + stime
    age_s = uptime - int(fields[19]) / ticks  # starttime, in ticks since boot
    return cpu_s / max(age_s, 60.0) if age_s > 0 else 0.0


def process_age_s() -> float:
    """Seconds since this process started (0 where ``/proc`` is not there)."""
    try:
        with open("/proc/self/stat") as f:
            start = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
    except (OSError, IndexError, ValueError):
        return 0.0
    return max(uptime - start / os.sysconf("SC_CLK_TCK"), 0.0)


def busy_cores(load: float | None = None, own: float | None = None) -> float:
    """Cores other processes keep busy: the 1-minute load average less :func:`own_load`."""
    if load is None:
        try:
            load = os.getloadavg()[0]
        except (AttributeError, OSError):
            return 0.0
    return max(0.0, load - (own_load() if own is None else own))


def frame_work(data: Any, cameras: int = 1) -> int:
    """Grid cells plus image pixels (``cameras`` images) of one frame of a ``data`` config section."""
    get = (lambda k: data[k]) if isinstance(data, dict) else (lambda k: getattr(data, k))
    return int(get("grid_h")) * int(get("grid_w")) + max(1, int(cameras)) * int(get("image_h")) * int(get("image_w"))


def choose_threads(
    work: int,
    requested: int = 0,
    ranks: int = 1,
    usable: int | None = None,
    busy: float | None = None,
    environ: dict | None = None,
) -> ThreadChoice:
    """The thread count for ``work`` (:func:`frame_work` x frames forwarded together) by the
    module's rule; ``requested`` > 0 (or ``OMP_NUM_THREADS`` in ``environ``) wins. ``ranks``:
    processes of this job sharing the machine's cores (CPU DDP)."""
    if requested and requested > 0:
        return ThreadChoice(int(requested), "requested")
    env = os.environ if environ is None else environ
    if str(env.get("OMP_NUM_THREADS", "")).strip().isdigit() and int(env["OMP_NUM_THREADS"]) > 0:
        return ThreadChoice(int(env["OMP_NUM_THREADS"]), "OMP_NUM_THREADS")
    usable = usable_cores() if usable is None else max(1, int(usable))
    busy = busy_cores() if busy is None else max(0.0, float(busy))
    free = min(max(usable - int(round(busy)), 1), usable) // max(1, int(ranks))
    wanted = min(max(int(work) // WORK_PER_THREAD, 1), usable)
    return ThreadChoice(max(1, min(wanted, free)), "rule", usable, busy, max(free, 1), wanted)


def apply_threads(choice: ThreadChoice) -> ThreadChoice:
    """``torch.set_num_threads`` per ``choice`` (returned)."""
    import torch

    if torch.get_num_threads() != choice.threads:
        torch.set_num_threads(choice.threads)
    return choice


def use_threads(
    data: Any,
    frames_together: int = 1,
    requested: int | None = 0,
    ranks: int = 1,
    say: Callable[[str], None] | None = None,
    cameras: int = 1,
) -> ThreadChoice | None:
    """Choose and set the threads of a CPU phase forwarding ``frames_together`` frames of the
    ``data`` config at once. ``requested``: N > 0 that many; 0 the rule; None leaves torch as
    the caller set it unless that is still every usable core (torch's start value: the rule
    then decides; a smaller count the caller chose is kept). ``say`` gets :meth:`ThreadChoice.line`."""
    import torch

    if requested is None:
        if torch.get_num_threads() < usable_cores():
            return None
        requested = 0
    choice = apply_threads(choose_threads(frame_work(data, cameras) * max(1, int(frames_together)), requested, ranks))
    if say is not None:
        say(choice.line())
    return choice
