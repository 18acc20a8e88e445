"""scripts/gpu_figures.sh in its CPU check mode (``--device cpu``, the tiny config and world, one
measurement of each kind): every part runs and the JSON has the keys the GPU run reports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.paths import REPO

SCRIPT = REPO / "scripts" / "gpu_figures.sh"


@pytest.mark.slow
def test_gpu_figures_script_writes_every_part_on_cpu(tmp_path):
    pytest.importorskip("embreex")
    out = tmp_path / "figures.json"
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        "OMP_NUM_THREADS": "1",
    }
    proc = subprocess.run(
        [
            "bash",
            str(SCRIPT),
            str(out),
            "--device",
            "cpu",
            "--config",
            "conf/experiment/tiny.yaml",
            "--preset",
            "tiny",
            "--batch-size",
            "1",
            "--precision",  # one precision here (a bench model process each); bf16 on CPU: test_model_benchmarks.py
            "bf16-mixed",
            "--iters",
            "1",
            "--warmup",
            "0",
            "--infer-frames",
            "1",
            "--threads",
            "1",
            "--sequences",
            "2",
            "--frames",
            "5",
            "--online-frames",
            "3",
            "--fit-seconds",
            "2",
            "--work",
            str(tmp_path / "work"),
            "data.batch_size=1",
            "data.num_workers=0",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(out.read_text())
    assert {
        "device",
        "device_name",
        "model",
        "grouping",
        "world",
        "online",
        "fit",
        "parts_s",
        "total_s",
        "finished",
    } <= set(got)
    model = got["model"]
    assert model["precision_option"] is True  # dvlo4d bench model takes --precision
    table = {(row["precision"], row["batch_size"]): row for row in model["table"]}
    assert set(table) == {("bf16-mixed", 1)}
    for row in table.values():
        assert row["train_ms_per_sub_clip"] > 0 and row["train_peak_mb"] is not None and row["infer_ms_per_pair"] > 0
    assert [level["level"] for level in got["grouping"]["levels"]] == [0, 1, 2, 3]
    assert got["world"]["sequences"] == ["00", "01"] and got["world"]["clip_len"] == 4
    assert got["online"]["frames"] == 3 and got["online"]["ms_per_frame"] > 0
    fit = got["fit"]
    assert fit["status"] == 0, fit.get("error")
    assert fit["optimizer_steps"] >= 1 and fit["batches"] >= 1
    assert 0.0 <= fit["wait_fraction"] < 1.0 and fit["train_s"] > 0
