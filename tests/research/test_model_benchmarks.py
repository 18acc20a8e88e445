"""``dvlo4d bench model`` and ``dvlo4d bench grouping`` run and report their figures (tiny sizes)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from dvlo4d.cli import main
from dvlo4d.config import load_config
from dvlo4d.model.network import DVLO4D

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
    cfg = load_config(TINY[0], TINY[1:])
    rows, cols, queries = cfg.data.grid_h, cfg.data.grid_w, []
    for sh, sw in cfg.model.strides:  # each level keeps every (sh, sw)-th pixel of the one below
        rows, cols = -(-rows // sh), -(-cols // sw)
        queries.append(rows * cols)
    assert [lv["queries"] for lv in out["levels"]] == queries == [512, 128, 64, 32]
    for lv in out["levels"]:
        assert lv["speedup"] > 0 and 0.0 <= lv["window_recall"] <= 1.0


@pytest.mark.slow
def test_bench_model_reports_speed_and_memory(capsys):
    args = [
        "bench",
        "model",
        "--config",
        *TINY,
        "--batch-size",
        "1",
        "2",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--frames",
        "1",
        "--checkpointing",
        "off",
        "--sub-clip-len",
        "1",
        "--threads",
        "1",
    ]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    cfg = load_config(TINY[0], TINY[1:])
    assert out["parameters"] == sum(p.numel() for p in DVLO4D(cfg.model).parameters())  # the network's count
    assert (out["grid"], out["image"], out["cameras"], out["sub_clip_len"]) == ([16, 256], [64, 192], 1, 1)
    assert math.isfinite(out["infer_ms_per_pair"]) and out["infer_ms_per_pair"] > 0
    (entry,) = out["training"]
    assert entry["activation_checkpointing"] is False
    lo, hi = entry["runs"]
    assert (lo["batch"], hi["batch"]) == (1, 2)
    assert all(math.isfinite(r["train_ms_per_sub_clip"]) and r["train_ms_per_sub_clip"] > 0 for r in (lo, hi))
    # the derived figures follow from the measured ones: slope per clip, extrapolation to 8 clips
    per_clip = hi["train_peak_mb"] - lo["train_peak_mb"]
    assert math.isclose(entry["per_clip_mb"], per_clip, rel_tol=1e-9, abs_tol=1e-9)
    est8 = lo["train_peak_mb"] + 7 * per_clip
    assert math.isclose(entry["batch_8_estimate_mb"], est8, rel_tol=1e-9, abs_tol=1e-9)
    assert entry["batch_8_fits_24gb"] is (est8 < 24 * 1024)


@pytest.mark.slow
def test_bench_model_runs_a_camera_ring(capsys):
    args = [
        "bench",
        "model",
        "--config",
        *TINY,
        "model.num_cameras=3",
        "--batch-size",
        "1",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--frames",
        "1",
        "--checkpointing",
        "off",
        "--sub-clip-len",
        "1",
        "--threads",
        "1",
    ]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cameras"] == 3 and out["infer_ms_per_pair"] > 0


@pytest.mark.slow
def test_bench_model_measures_bf16_mixed_beside_float32(capsys):
    args = [
        "bench",
        "model",
        "--config",
        *TINY,
        "--batch-size",
        "1",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--frames",
        "1",
        "--checkpointing",
        "off",
        "--sub-clip-len",
        "1",
        "--threads",
        "1",
        "--precision",
        "32-true",
        "bf16-mixed",
    ]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert [e["precision"] for e in out["training"]] == ["32-true", "bf16-mixed"]
    (ratio,) = out["precision_ratios"]
    fp32, bf16 = (e["runs"][0]["train_ms_per_sub_clip"] for e in out["training"])
    assert ratio["precision"] == "bf16-mixed" and ratio["batch"] == 1
    assert math.isclose(ratio["ms_ratio"], bf16 / fp32, rel_tol=1e-9)
    with pytest.raises(SystemExit, match="16-mixed needs a CUDA"):
        main(["bench", "model", "--config", *TINY, "--precision", "16-mixed"])
