"""``dvlo4d bench learning``: the curve callback charges training time only, scores at its marks,
stops at the budget, and its scorer reads the held-out sequences like ``dvlo4d evaluate``."""

from __future__ import annotations

import json
import time
from argparse import Namespace

import lightning as L
import numpy as np
import pytest

from dvlo4d.benchmarks import learning
from dvlo4d.config import load_config
from dvlo4d.training.train import fit
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"


class TrainingClock(L.Callback):
    """The curve's training time at every batch end, read just before the curve decides."""

    def __init__(self, curve) -> None:
        self.curve, self.seen = curve, []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.seen.append(self.curve.training_s())


@pytest.mark.slow
def test_curve_charges_training_time_only_and_stops_at_the_budget(tiny_world, tmp_path):
    held = learning.HeldOut("validation", tiny_world["val"], ["08"], mean_velocity_t_rel=50.0, zero_motion_t_rel=80.0)
    real_score = learning.make_scorer(held, probe_frames=5)
    calls = []

    def slow_score(module):  # scoring time must not count against the budget
        calls.append(module.training)
        time.sleep(1.5)
        return real_score(module)

    budget_s = 4.0
    curve = learning._lightning_callback()(budget_s, 2, slow_score)
    clock = TrainingClock(curve)
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **{"trainer.max_epochs": 1000}))
    t0 = time.perf_counter()
    trainer, module = fit(cfg, extra_callbacks=[clock, curve])
    wall = time.perf_counter() - t0
    pts = curve.points
    assert len(pts) == 3 and all(calls)  # the start and two marks, each scored in training mode
    assert module.training
    minutes = [p["minutes"] * 60 for p in pts]
    rounding = 0.0005 * 60  # points store minutes rounded to 3 decimals: up to 0.03 s off
    assert minutes[0] < 0.5 and minutes[1] >= budget_s / 2 - rounding and minutes[2] >= budget_s - rounding
    # stopped at the first batch end past the budget: no earlier batch end had spent it
    assert clock.seen and all(t < budget_s for t in clock.seen[:-1])
    assert wall >= budget_s + 3 * 1.5  # the scoring ran on top of the training budget
    assert [p["steps"] for p in pts] == sorted(p["steps"] for p in pts) and pts[-1]["steps"] == trainer.global_step > 0
    # (on a busy machine one batch can outlast half the budget: the end may count no more pairs)
    assert pts[0]["pairs_seen"] == 0 and pts[-1]["pairs_seen"] >= pts[1]["pairs_seen"] > 0
    assert pts[2]["pairs_per_s"] == pytest.approx(pts[2]["pairs_seen"] / minutes[2], rel=0.02)
    probe = pts[-1]["probe"]
    assert probe["pairs"] == 3 * 4 and np.isfinite(probe["forward"])
    assert set(pts[-1]["t_rel"]) == {"08"}


def test_compare_plots_saved_curves(tmp_path):
    point = {
        "minutes": 1.0,
        "steps": 10,
        "pairs_per_s": 5.0,
        "ratio": 0.8,
        "probe": {"forward_corr": 0.1, "yaw_corr": -0.2},
    }
    files = []
    for name, ratio in (("main", 0.8), ("new", 0.5)):
        f = tmp_path / name / "curve.json"
        f.parent.mkdir()
        f.write_text(
            json.dumps(
                {
                    "label": name,
                    "heldout": "validation",
                    "points": [point, {**point, "minutes": 2.0, "steps": 20, "ratio": ratio}],
                }
            )
        )
        files.append(str(f))
    out = learning.run(Namespace(compare=files, out=str(tmp_path / "cmp")))
    assert out["compare"] == ["main", "new"] and (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000
    assert [p["ratio"] for p in out["points"]["new"]] == [0.8, 0.5]
