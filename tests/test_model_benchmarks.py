"""``dvlo4d bench model`` and ``dvlo4d bench grouping`` run and report their figures (tiny sizes)."""
from __future__ import annotations

import json

import pytest
import torch

from dvlo4d.cli import main

TINY = ["conf/experiment/tiny.yaml", "data.grid_h=16", "data.grid_w=256", "data.image_h=64", "data.image_w=192"]


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """``--threads`` sets torch's thread count for the process; restore it for later tests."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def test_bench_grouping_reports_speedup_and_recall(capsys):
    assert main(["bench", "grouping", "--config", *TINY, "--iters", "1", "--threads", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [lv["queries"] for lv in out["levels"]] == [512, 128, 64, 32]
    for lv in out["levels"]:
        assert lv["speedup"] > 0 and 0.0 <= lv["window_recall"] <= 1.0


def test_bench_model_reports_speed_and_memory(capsys):
    args = ["bench", "model", "--config", *TINY, "--batch-size", "1", "2", "--iters", "1", "--warmup", "0",
            "--frames", "1", "--checkpointing", "off", "--sub-clip-len", "1", "--threads", "1"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["parameters"] > 0 and out["infer_ms_per_pair"] > 0
    (entry,) = out["training"]
    assert [r["batch"] for r in entry["runs"]] == [1, 2]
    assert all(r["train_ms_per_sub_clip"] > 0 and r["train_peak_mb"] > 0 for r in entry["runs"])
    assert isinstance(entry["batch_8_fits_24gb"], bool)


def test_bench_model_runs_a_camera_ring(capsys):
    args = ["bench", "model", "--config", *TINY, "model.num_cameras=3", "--batch-size", "1", "--iters", "1",
            "--warmup", "0", "--frames", "1", "--checkpointing", "off", "--sub-clip-len", "1", "--threads", "1"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cameras"] == 3 and out["infer_ms_per_pair"] > 0
