"""The demo's dashboards (dvlo4d/demo/dashboard.py) and budget (dvlo4d/demo/budget.py): held-out points
in TensorBoard, per-step training scalars, the tally of what was trained, the known-noise filters,
and a budget that refuses at once what it cannot fit."""

from __future__ import annotations

import logging
import warnings

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from dvlo4d import cli
from dvlo4d.config import load_config
from dvlo4d.demo.budget import MIN_TRAIN_S, BudgetError, Costs, check_left, heldout_points_s, margin_s, plan_budget
from dvlo4d.demo.dashboard import HeldoutEvaluation, TrainingTally
from dvlo4d.evaluation.evaluate import evaluate
from dvlo4d.training.train import fit, run_dir
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

NOISE = ("litlogger", "isinstance(treespec, LeafSpec)", "`IterableDataset` has `__len__`", "`weights_only` was not set")


@pytest.fixture(scope="module")
def dashboard_run(tiny_world, tmp_path_factory):
    """Three training batches of the tiny net with a held-out point due at every batch."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = load_config(
        REPO / "conf" / "experiment" / "tiny.yaml",
        tiny_overrides(
            tiny_world,
            tmp_path_factory.mktemp("dash"),
            **{"run.name": "dash", "trainer.limit_train_batches": 3, "trainer.check_val_every_n_epoch": 100},
        ),
    )
    said: list[str] = []
    tally = TrainingTally()
    heldout = HeldoutEvaluation(
        tiny_world["val"], ["08"], at_s=[0.0, 0.0, 0.0], phase_s=1e9, tally=tally, say=said.append
    )
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.INFO)
    handler.emit = records.append  # every Lightning log line of the run
    lightning_log = logging.getLogger("lightning.pytorch")
    lightning_log.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            trainer, _ = fit(cfg, extra_callbacks=[tally, heldout])
    finally:
        lightning_log.removeHandler(handler)
        torch.set_num_threads(before)
    events = EventAccumulator(str(run_dir(cfg)), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    return {
        "cfg": cfg,
        "trainer": trainer,
        "tally": tally.tally,
        "heldout": heldout,
        "said": said,
        "events": events,
        "warnings": [str(w.message) for w in caught],
        "log": [r.getMessage() for r in records],
    }


@pytest.mark.slow
def test_heldout_points_reach_tensorboard_and_the_console(dashboard_run, tiny_world, tmp_path):
    ev, trainer = dashboard_run["events"], dashboard_run["trainer"]
    tags = ev.Tags()
    for tag in ("val/t_rel/08", "val/r_rel/08", "val/rpe_t/08", "val/t_rel_mean", "val/rpe_t_mean"):
        assert len(ev.Scalars(tag)) == 3, tag  # one point per batch: three evaluation points
    assert len(ev.Images("val/trajectory/08")) == 3
    steps = [e.step for e in ev.Scalars("val/rpe_t/08")]
    assert steps == sorted(steps) and steps[-1] == trainer.global_step
    # the last point (after the last batch) is what dvlo4d evaluate scores on last.ckpt
    ckpt = run_dir(dashboard_run["cfg"]) / "checkpoints" / "last.ckpt"
    main = evaluate(ckpt, ["08"], tmp_path, shards=tiny_world["val"], progress=False)[0]
    assert ev.Scalars("val/rpe_t/08")[-1].value == pytest.approx(main.sequences["08"].rpe.trans_rmse, rel=1e-5)
    said = [s for s in dashboard_run["said"] if "mean t_rel" in s]  # a slow point also says its progress
    assert len(said) == 3 and all("held-out" in s and "08:" in s for s in said)
    # training scalars per step (log_every_n_steps=1): losses and the learnable weights
    assert {"train/loss_step", "train/loss_l0_step", "train/k_t_step", "train/k_q_step"} <= set(tags["scalars"])
    assert len(ev.Scalars("train/k_q_step")) == 3  # one per batch (the mean of its sub-clip steps)


def test_tally_counts_what_was_trained(dashboard_run):
    t, trainer, cfg = dashboard_run["tally"], dashboard_run["trainer"], dashboard_run["cfg"]
    B, T = cfg.data.batch_size, cfg.data.clip_len
    assert (t.batches, t.clips, t.pairs) == (3, 3 * B, 3 * B * T)
    sub_clips = -(-T // cfg.data.sub_clip_len)  # one optimizer step per sub-clip
    assert t.optimizer_steps == trainer.global_step == 3 * sub_clips
    assert t.eval_s > 0 and t.train_s > 0 and 0 < t.epochs <= 1.0
    assert "optimizer steps" in t.sentence() and f"{3 * B * T} frame pairs" in t.sentence()


def test_known_framework_noise_is_silenced(dashboard_run):
    assert not [w for w in dashboard_run["warnings"] if any(n in w for n in NOISE)]
    assert not [m for m in dashboard_run["log"] if any(n in m for n in NOISE)]
    assert any("max_epochs=1" in m for m in dashboard_run["log"])  # other Lightning lines still come
    # the filters are targeted: other warnings still show
    from dvlo4d.training.warning_filters import silence_known_noise

    silence_known_noise()
    with pytest.warns(UserWarning, match="something else"):
        warnings.warn("something else", UserWarning, stacklevel=1)


def test_budget_refuses_at_once_what_it_cannot_fit():
    costs = Costs()
    fresh = dict(world_frames_todo=1800, shard_frames_todo=1800, heldout_pairs=598, heldout_frames=600, kiss_icp=True)
    with pytest.raises(BudgetError, match=r"--minutes 3 cannot fit the demo: the synthetic world \(1800 frames\)"):
        plan_budget(3, **fresh)
    plan = plan_budget(10, **fresh)
    assert plan.world_s == pytest.approx(1800 * costs.world_s_per_frame)
    assert plan.world_s + plan.shards_s + plan.final_s + plan.train_s == pytest.approx(600)
    again = plan_budget(3, **{**fresh, "world_frames_todo": 0, "shard_frames_todo": 0})
    assert again.world_s == again.shards_s == 0 and again.train_s >= MIN_TRAIN_S
    assert margin_s(3) == 60 and margin_s(30) == 180
    assert check_left(3, 10.0, 50.0) == pytest.approx(120.0)
    with pytest.raises(BudgetError, match="took 150 s"):
        check_left(3, 150.0, 50.0)
    points = heldout_points_s(90.0, 3)
    assert points == pytest.approx([30.0, 60.0])  # with the final evaluation: three points
    assert len(heldout_points_s(600.0, 10)) == 2 and len(heldout_points_s(3600.0, 60)) == 6


def test_demo_refuses_a_budget_it_cannot_fit_before_doing_anything(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = cli.main(["demo", "--out", str(out), "--minutes", "1", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--minutes 1 cannot fit the demo" in err and "use --minutes" in err
    assert not (out / "kitti").exists() and not (out / "shards").exists()  # nothing generated


def test_budget_stop_keeps_the_final_evaluation_inside_the_budget():
    import time
    from types import SimpleNamespace

    from dvlo4d.demo.dashboard import BudgetStop

    reserve = [10.0]
    stop = BudgetStop(time.monotonic() + 60.0, lambda: reserve[0])
    trainer = SimpleNamespace(should_stop=False)
    stop.on_train_batch_end(trainer)
    assert not trainer.should_stop  # 10 s of final evaluation fit in the 60 s left
    reserve[0] = 75.0  # the held-out points measured a slower machine
    stop.on_train_batch_end(trainer)
    assert trainer.should_stop and stop.stopped_early
