"""``dvlo4d bench paired``: two checkouts side by side in one process, their steps alternated."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch

import dvlo4d
from dvlo4d.benchmarks.paired import load_tree, parse_tree
from dvlo4d.cli import main
from tests.helpers.paths import REPO

SMALL = "data.grid_h=16,data.grid_w=128,data.image_h=32,data.image_w=96"


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_paired_runs_every_tree_and_gives_ratios_to_the_first(capsys):
    args = ["bench", "paired", "--config", "conf/experiment/tiny.yaml", "--iters", "2", "--threads", "1"]
    assert main([*args, "--tree", f"a={REPO}:{SMALL}", "--tree", f"b={REPO}:{SMALL},model.cost_k=2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["baseline"] == "a" and list(out["trees"]) == ["a", "b"]
    a, b = out["trees"]["a"], out["trees"]["b"]
    assert a["path"] == b["path"] == str(REPO) and b["overrides"][-1] == "model.cost_k=2"
    assert a["train_ms"] > 0 and a["infer_ms"] > 0 and "train_ratio" not in a
    lo, hi = b["train_ratio_range"]
    assert 0 < lo <= b["train_ratio"] <= hi and b["infer_ratio"] > 0


def test_each_tree_runs_its_own_code_and_the_running_package_is_restored(tmp_path):
    other = tmp_path / "other"
    shutil.copytree(REPO / "dvlo4d", other / "dvlo4d", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(REPO / "conf", other / "conf")
    with (other / "dvlo4d" / "benchmarks" / "model.py").open("a") as fh:
        fh.write('\nTREE_MARK = "other"\n')
    tree = load_tree(other, "conf/experiment/tiny.yaml", SMALL.split(","), batch=1)
    assert tree["bm"].TREE_MARK == "other" and Path(tree["bm"].__file__).is_relative_to(other)
    assert sys.modules["dvlo4d"] is dvlo4d and not hasattr(sys.modules.get("dvlo4d.benchmarks.model"), "TREE_MARK")
    assert str(other) not in sys.path


def test_a_tree_that_is_no_checkout_or_a_bad_spec_is_named(tmp_path):
    with pytest.raises(SystemExit, match="not a dvlo4d checkout"):
        parse_tree(f"x={tmp_path}")
    with pytest.raises(SystemExit, match="NAME=PATH"):
        parse_tree("just-a-path")
    name, root, overrides = parse_tree(f"head={REPO}:a=1,b=2")
    assert (name, root, overrides) == ("head", REPO, ["a=1", "b=2"])
