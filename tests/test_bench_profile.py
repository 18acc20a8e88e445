"""``dvlo4d bench profile`` (issue 40.1): where a step's time goes, on the tiny network."""

from __future__ import annotations

import json

import pytest
import torch

from dvlo4d.benchmarks.profile import ModuleTimer, module_groups
from dvlo4d.cli import main
from dvlo4d.config import load_config
from dvlo4d.model.dvlo4d import DVLO4D

SMALL = ["--config", "tiny", "data.grid_h=16", "data.grid_w=128", "data.image_h=32", "data.image_w=96"]


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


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
