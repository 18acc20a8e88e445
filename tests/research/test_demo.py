"""A short demo run: every file the demo promises exists and the summary agrees with the table."""

from __future__ import annotations

import json

import cv2
import pytest
from omegaconf import OmegaConf

from dvlo4d.demo import DemoPlan, run_demo


@pytest.mark.slow
def test_short_demo_writes_consistent_outputs(tmp_path, capsys):
    pytest.importorskip("embreex")
    plan = DemoPlan(
        tmp_path / "demo",
        minutes=30,
        train_sequences=["00", "01"],
        heldout_sequences=["20"],
        frames=29,
        heldout_frames=25,
    )
    quick = ["trainer.max_epochs=1", "trainer.limit_train_batches=2", "data.clip_len=4"]
    summary = run_demo(plan=plan, overrides=quick, progress=False)
    out = capsys.readouterr().out
    assert "Mean velocity" in out and "Zero motion" in out and "ratio" in out
    on_disk = json.loads((plan.out / "demo_summary.json").read_text())
    assert on_disk["passed"] == summary["passed"] and on_disk["target_ratio"] == 0.2
    probe = on_disk["pair_probe"]  # held-out pairs alone, reversed and identical (dvlo4d/evaluation/probe.py)
    assert probe["pairs"] == 3 * (plan.probe_frames - 1) and "pair probes" in out
    assert set(probe) >= {"forward", "reversed_forward", "identical_translation", "true_forward", "yaw_corr"}
    assert "yaw of the same pairs" in out
    metrics = json.loads((plan.eval_dir / "metrics.json").read_text())
    assert set(summary["sequences"]) == {"20"}
    assert (plan.eval_dir / "poses" / "20.txt").read_text().count("\n") == 25
    assert (plan.eval_dir / "table.md").is_file() and (plan.eval_dir / "metrics.csv").is_file()
    img = cv2.imread(str(plan.eval_dir / "plots" / "trajectory_20.png"))
    assert img is not None and img.std() > 0
    assert set(metrics["baselines"]) == {"Zero motion", "Mean velocity", "KISS-ICP"}  # the classical peer too
    # what was trained, beside the table: one epoch of batches of 8 clips of 4 pairs (14 clips: one
    # full batch), far too short to mean much
    trained = on_disk["trained"]
    assert trained["batches"] == 1 and trained["pairs"] == 8 * 4 and trained["epochs"] == 1.0
    assert (
        trained["optimizer_steps"]
        == json.loads((plan.out / "runs" / "demo" / "training_done.json").read_text())["global_step"]
    )
    assert f"trained: {trained['optimizer_steps']} optimizer steps" in out and "TOO SHORT TO MEAN MUCH" in out
    assert "[demo] budget 30 min" in out and "min end to end (budget 30 min" in out
    # the final table's row is the last held-out point in TensorBoard, with its trajectory image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(plan.out / "runs" / "demo"), size_guidance={"images": 0})
    events.Reload()
    assert events.Scalars("val/rpe_t/20")[-1].value == pytest.approx(
        metrics["sequences"]["20"]["rpe"]["trans_rmse"], rel=1e-6
    )
    assert len(events.Images("val/trajectory/20")) >= 1
    # the held-out sequence here is shorter than 100 m: no KITTI segment, t_rel is null (NaN)
    assert metrics["baselines"]["Mean velocity"]["mean_of_sequences"]["t_rel"] == on_disk["mean_velocity_t_rel_mean"]
    # the lr anneal is spread over the budget: 30 minutes decay every 2 epochs (demo.decay_interval)
    trained = OmegaConf.load(plan.out / "runs" / "demo" / "config.yaml")
    assert trained.optim.decay_every_epochs == 2 and trained.data.reverse_prob == 0.5
    # a re-run reuses the world, the shards and the finished run: no training again
    ckpt = plan.out / "runs" / "demo" / "checkpoints" / "last.ckpt"
    mtime = ckpt.stat().st_mtime
    again = run_demo(plan=plan, overrides=quick, progress=False)
    assert ckpt.stat().st_mtime == mtime and again["t_rel_mean"] == pytest.approx(summary["t_rel_mean"], nan_ok=True)


def test_demo_config_trains_the_tiny_network():
    from dvlo4d.config import load_config, to_dict
    from dvlo4d.demo import DEMO_CONFIG

    demo, tiny = (to_dict(load_config(p))["model"] for p in (DEMO_CONFIG, DEMO_CONFIG.parent / "tiny.yaml"))
    assert DEMO_CONFIG.name == "demo.yaml"
    switches = {
        "head_dropout": 0.0,
        "pose_solver": "point_to_plane",
        "fine_cost_target": "input",
        "solver_iterations": 3,
        "history_len": 5,
        "tiu_update": "anchored",
    }
    assert {k: demo.pop(k) for k in switches} == switches
    assert {k: tiny.pop(k) for k in switches} == {
        "head_dropout": 0.5,
        "pose_solver": "regression",
        "fine_cost_target": "level",
        "solver_iterations": 1,
        "history_len": 10,
        "tiu_update": "residual",
    }
    assert demo == tiny  # the network is tiny's but for the refinement and TIU switches (and no dropout)
    # every bank slot is filled in training as at test: the last sub-clip of a clip sees T_h poses
    data = load_config(DEMO_CONFIG).data
    assert data.clip_len >= switches["history_len"] + data.sub_clip_len


def test_the_short_run_flag_follows_the_probes_not_the_step_count():
    from dvlo4d.demo import trained_note

    trained = {"optimizer_steps": 327, "epochs": 6.06, "pairs": 6976, "train_s": 390.0}
    assert trained_note(trained, True) == (
        "trained: 327 optimizer steps, 6.06 epochs, 6976 frame pairs in 6.5 min (17.9 pairs/s)"
    )
    on = trained_note({**trained, "cpu": "AMD EPYC", "cores": 2, "torch_threads": 1}, True)
    assert on.endswith("(17.9 pairs/s on AMD EPYC, 1 torch threads)")  # where the rate was measured
    assert "TOO SHORT TO MEAN MUCH" in trained_note({**trained, "optimizer_steps": 5000}, False)
    assert trained_note({}, True).startswith("trained: unknown")


def test_a_run_far_short_of_its_planned_steps_prints_the_command_that_reaches_them():
    from dvlo4d.demo import trained_note
    from dvlo4d.demo.budget import HELDOUT_SHARE, planned_steps

    # a busy laptop: 33 of the ~280 steps a 10-minute budget plans (train_s 500 s at 0.7 steps/s)
    planned = planned_steps(500.0)
    assert planned == int(500 * (1 - HELDOUT_SHARE) * 0.7)
    trained = {"optimizer_steps": 33, "epochs": 0.6, "pairs": 700, "train_s": 300.0, "planned_steps": planned}
    note = trained_note(trained, True, "dvlo4d demo --out d --seed 1", 10.0)
    # 247 more steps at 0.11 steps/s, training 80 % of its phase: 10 + 247 / 0.11 / 0.8 / 60 = 56.8 -> 57
    assert f"SHORT: the budget planned ~{planned} steps (this machine trained 0.11 steps/s)" in note
    assert note.endswith("for the planned result: dvlo4d demo --out d --seed 1 --retrain --minutes 57")
    assert "SHORT" not in trained_note({**trained, "optimizer_steps": planned // 2 + 1}, True)
    assert "--retrain" not in trained_note({**trained, "optimizer_steps": 0}, True)  # no rate to scale


def test_the_anneal_scales_with_the_budget():
    from dvlo4d.demo import decay_interval

    assert [decay_interval(m) for m in (5, 10, 20, 30, 60, 120)] == [1, 1, 1, 2, 3, 6]


def test_demo_refuses_ddp_overrides_before_doing_anything(tmp_path):
    """A DDP child re-runs the command from the top (world, run folder, evaluation): the demo
    trains in one process and says where to train on several ranks."""
    from dvlo4d.errors import ConfigError

    plan = DemoPlan(tmp_path / "demo", minutes=30)
    with pytest.raises(ConfigError, match="bench learning"):
        run_demo(plan=plan, overrides=["trainer.devices=2", "trainer.strategy=ddp"], progress=False)
    assert not (plan.out / "kitti").exists()
