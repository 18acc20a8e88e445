"""The thread rule (dvlo4d/runtime/threads.py): model size, free cores, overrides; and the CPU paths that use it."""

from __future__ import annotations

import pytest
import torch

from dvlo4d.runtime.threads import WORK_PER_THREAD, ThreadChoice, busy_cores, choose_threads, frame_work, use_threads

TINY = {"grid_h": 16, "grid_w": 256, "image_h": 64, "image_w": 192}
PAPER = {"grid_h": 64, "grid_w": 1800, "image_h": 384, "image_w": 1296}
QUIET: dict = {}  # no OMP_NUM_THREADS


def test_tiny_models_get_one_thread_for_evaluation_on_any_machine():
    work = frame_work(TINY)
    assert work == 16 * 256 + 64 * 192
    for usable in (1, 2, 8, 64):
        assert choose_threads(work, usable=usable, busy=0.0, environ=QUIET).threads == 1


def test_training_batches_use_the_free_cores_only():
    work = frame_work(TINY) * 8  # the demo's batch of 8 clips
    assert choose_threads(work, usable=2, busy=0.0, environ=QUIET).threads == 2  # a quiet 2-core machine
    busy = choose_threads(work, usable=2, busy=2.1, environ=QUIET)  # two other CPU-bound jobs
    assert busy.threads == 1 and busy.free == 1 and busy.wanted == 2
    assert "1 of 2 cores free" in busy.line() and "trainer.cpu_threads" in busy.line()


def test_a_big_model_wants_threads_up_to_the_free_cores():
    work = frame_work(PAPER)
    assert work // WORK_PER_THREAD == 9
    assert choose_threads(work, usable=16, busy=0.0, environ=QUIET).threads == 9
    assert choose_threads(work, usable=16, busy=12.4, environ=QUIET).threads == 4
    assert choose_threads(work, usable=4, busy=0.0, environ=QUIET).threads == 4
    # CPU DDP ranks share the machine's cores
    assert choose_threads(work, ranks=2, usable=16, busy=0.0, environ=QUIET).threads == 8


def test_explicit_counts_always_win():
    work = frame_work(PAPER)
    assert choose_threads(work, requested=3, usable=1, busy=5.0, environ=QUIET) == ThreadChoice(3, "requested")
    assert choose_threads(work, usable=16, busy=0.0, environ={"OMP_NUM_THREADS": "2"}).threads == 2


def test_busy_cores_leave_out_this_process_own_load():
    assert busy_cores(load=3.0, own=1.0) == 2.0
    assert busy_cores(load=0.5, own=1.0) == 0.0


def test_use_threads_keeps_a_count_the_caller_lowered():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert use_threads(PAPER, 1, requested=None) is None and torch.get_num_threads() == 1
        said: list[str] = []
        choice = use_threads(TINY, 1, requested=0, say=said.append)
        assert choice.threads == torch.get_num_threads() == 1 and said == [choice.line()]
        assert use_threads(TINY, 1, requested=2).threads == torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_fit_on_a_cpu_applies_the_rule_when_cpu_threads_is_0():
    from types import SimpleNamespace

    from dvlo4d.training.runtime_callbacks import CpuThreads

    before = torch.get_num_threads()
    cfg = SimpleNamespace(
        trainer=SimpleNamespace(cpu_threads=0),
        data=SimpleNamespace(batch_size=1, **TINY),
        model=SimpleNamespace(num_cameras=1),
    )
    trainer = SimpleNamespace(
        strategy=SimpleNamespace(root_device=torch.device("cpu")), world_size=1, num_nodes=1, is_global_zero=True
    )
    said: list[str] = []
    try:
        torch.set_num_threads(2)
        CpuThreads(say=said.append).setup(trainer, SimpleNamespace(cfg=cfg), "fit")
        assert torch.get_num_threads() == 1 and said[0].startswith("torch threads: 1")
        cfg.trainer.cpu_threads = 2  # an explicit count: fit sets it itself, the callback leaves it
        torch.set_num_threads(2)
        CpuThreads(say=said.append).setup(trainer, SimpleNamespace(cfg=cfg), "fit")
        assert torch.get_num_threads() == 2 and len(said) == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
def test_bench_threads_reports_each_count_against_one_thread_of_the_same_run():
    import argparse
    import multiprocessing

    from dvlo4d.benchmarks import thread_scaling as bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(
        [
            "--threads",
            "2",
            "--frames",
            "1",
            "--rounds",
            "1",
            "--no-train",
            "--load",
            "1",
            "data.grid_w=64",
            "data.image_w=64",
            "data.image_h=32",
        ]
    )
    result = bench.run(args)
    assert [r["threads"] for r in result["rows"]] == [1, 2]  # the 1-thread baseline first
    assert result["rows"][0]["infer_ratio"] == 1.0 and result["rows"][1]["infer_ratio"] > 0
    assert result["load"]["loaders"] == 1 and result["rule"]["inference"] == 1
    assert not multiprocessing.active_children()  # the busy loop is stopped
