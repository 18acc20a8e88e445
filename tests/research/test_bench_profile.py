"""``dvlo4d bench profile`` (issue 40.1): where a step's time goes, on the tiny network."""

from __future__ import annotations

import json

import pytest
import torch

from dvlo4d.benchmarks.profile import ModuleTimer, module_groups, self_cpu_times
from dvlo4d.cli import main
from dvlo4d.config import load_config
from dvlo4d.model.network import DVLO4D

SMALL = ["--config", "tiny", "data.grid_h=16", "data.grid_w=128", "data.image_h=32", "data.image_w=96"]


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_profile_accounts_for_the_whole_step_by_module_and_names_the_operators(capsys):
    args = ["bench", "profile", *SMALL, "model.pose_solver=point_to_plane", "--batch-size", "1"]
    assert main([*args, "--iters", "1", "--warmup", "0", "--top", "5", "--threads", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pose_solver"] == "point_to_plane" and out["batch"] == 1 and out["grid"] == [16, 128]
    assert out["roof"]["matmul_gflops_per_s"] > 0 and out["roof"]["copy_gb_per_s"] > 0
    for part, levels in (("train", 3), ("infer", 3)):
        p = out[part]
        names = [m["module"] for m in p["modules"]]
        # every refinement level's pose step and cost volume, the encoders and the TIU are timed
        for i in range(levels):
            assert f"refine.{i}.solver" in names and f"refine.{i}.cost_volume" in names
        assert {"encoder.image", "encoder.points.0", "coarse", "interaction"} <= set(names)
        # the parts are disjoint and the last line holds the rest: the shares add up to the step
        assert sum(m["share"] for m in p["modules"]) == pytest.approx(1.0, abs=0.01)
        assert all(m["ms"] >= 0 for m in p["modules"][:-1])
        assert len(p["top_ops"]) == 5 and all(o["op"].startswith("aten::") or o["op"] for o in p["top_ops"])
        assert p["gflop"] > 0 and 0 < p["compute_roof_fraction"] < 1 and 0 <= p["gather_index_share"] <= 1
    assert out["train"]["includes_backward"] and not out["infer"]["includes_backward"]
    # training does more work than one online step: backward, T_s pairs
    assert out["train"]["gflop"] > 2 * out["infer"]["gflop"]


def test_module_timer_counts_each_call_and_its_time():
    cfg = load_config("tiny")
    net = DVLO4D(cfg.model)
    groups = module_groups(net)
    assert {"refine.0.cost_volume", "refine.0.head", "refine.2.up_embedding"} <= set(groups)
    assert not any(a != b and b.startswith(a + ".") for a in groups for b in groups)
    timer = ModuleTimer({"encoder.image": groups["encoder.image"]}, lambda: None)
    image = torch.zeros(1, 1, 3, 32, 96)
    groups["encoder.image"](image.flatten(0, 1))
    groups["encoder.image"](image.flatten(0, 1))
    timer.remove()
    groups["encoder.image"](image.flatten(0, 1))  # after remove(): not counted
    assert timer.calls["encoder.image"] == 2 and timer.seconds["encoder.image"] > 0


def test_self_cpu_times_equal_the_profilers_key_averages():
    """The operator table of the profile, computed from the kineto events directly, equals
    ``key_averages()``'s self CPU time and count for every operator: nested calls (a linear's
    addmm), an operator inside one of its name (remainder, arange), backward and the optimizer."""
    from torch.profiler import ProfilerActivity, profile

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(16, 32), torch.nn.ReLU(), torch.nn.Linear(32, 1))
    opt = torch.optim.Adam(net.parameters())
    x = torch.randn(8, 16)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(3):
            idx = torch.arange(8) % 5
            loss = torch.where(idx[:, None] > 2, net(x), -net(x)).sum()
            loss.backward()
            opt.step()
    want = {e.key: (e.self_cpu_time_total, e.count) for e in prof.key_averages() if e.self_cpu_time_total > 0}
    got = self_cpu_times(prof.profiler.kineto_results.events())
    assert {"aten::addmm", "aten::remainder", "aten::arange", "Optimizer.step#Adam.step"} <= set(got)
    assert set(got) == set(want)
    for name, (us, calls) in want.items():
        assert got[name][0] == pytest.approx(us, rel=1e-6, abs=1e-3) and got[name][1] == calls, name
    # the check can fail: durations without the children's subtracted are another table
    total = {e.name(): 0.0 for e in prof.profiler.kineto_results.events()}
    for e in prof.profiler.kineto_results.events():
        total[e.name()] += e.duration_ns() / 1e3
    assert total["aten::linear"] > 1.5 * want.get("aten::linear", (0.0, 0))[0]
