"""The demo's budget on a slow machine (dvlo4d/demo/budget.py LiveBudget with the demo's callbacks of
dvlo4d/demo/dashboard.py), driven by a slowed clock: every unit of work advances the clock by
the plan's cost times the slowdown, so no test waits or reads the wall clock."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dvlo4d.demo import dashboard
from dvlo4d.demo.budget import MIN_FINAL_FRAMES, Costs, LiveBudget, check_left, heldout_points_s, margin_s, plan_budget
from dvlo4d.demo.dashboard import BudgetStop, HeldoutEvaluation, HeldoutScores

SEQS = ["20", "21"]
FRAMES = 300  # per held-out sequence, as the demo's
BATCH_S = 1.2  # one training batch of the demo on the plan's machine (8 clips x 8 pairs)


class SlowClock:
    """A clock that only moves when work is done."""

    def __init__(self) -> None:
        self.t = 5000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds


def final_cost(final, slow: float, costs: Costs, final_slow: float | None = None) -> float:
    """What the final evaluation the plan chose really costs on a machine ``slow`` times the plan's."""
    s = slow if final_slow is None else final_slow
    frames, n = final.frames or FRAMES, final.sequences or len(SEQS)
    return (
        costs.fixed_s * min(s, 2.0)
        + n * (frames - 1) * costs.eval_s_per_pair * s
        + (n * frames * costs.kiss_icp_s_per_frame * s if final.kiss_icp else 0.0)
        + (n * 60 * costs.eval_s_per_pair * s if final.probes else 0.0)
    )


def run_slowed(monkeypatch, slow: float, minutes: float, fresh: bool, final_slow: float | None = None):
    """The demo's sequence of phases (dvlo4d/demo/__init__.py run_demo) with every cost ``slow`` times the plan's."""
    costs, clock = Costs(), SlowClock()
    budget = plan_budget(
        minutes, 1800 if fresh else 0, 1800 if fresh else 0, len(SEQS) * (FRAMES - 1), len(SEQS) * FRAMES, kiss_icp=True
    )
    live = LiveBudget(budget, len(SEQS) * FRAMES, len(SEQS), True, clock=clock)
    for name, planned in (("the world", budget.world_s), ("the shards", budget.shards_s)):
        if planned:
            live.begin(name, planned)
            clock.advance(planned * slow)
            live.end()
    train_s = check_left(minutes, live.elapsed_s(), budget.final_s)
    rate = costs.eval_s_per_pair * slow

    def score(module, shards, sequences, frames=None, tick=None):  # the network over the held-out pairs
        per_seq = frames or FRAMES
        total, done = len(sequences) * (per_seq - 1), 0
        while done < total:
            n = min(8, total - done)
            clock.advance(n * rate)
            done += n
            if tick is not None:
                tick(done, total)
        poses = np.repeat(np.eye(4)[None], per_seq, axis=0)
        nan = {s: float("nan") for s in sequences}
        return HeldoutScores(
            module.global_step, nan, nan, nan, float("nan"), float("nan"), {s: (poses, poses) for s in sequences}
        )

    monkeypatch.setattr(dashboard, "score_heldout", score)
    said: list[str] = []
    heldout = HeldoutEvaluation("unused", SEQS, heldout_points_s(train_s, minutes), train_s, say=said.append, live=live)
    live.begin_training(train_s)
    stop = BudgetStop(live.deadline, live.final_reserve_s, clock=clock)
    trainer = SimpleNamespace(
        should_stop=False, is_global_zero=True, loggers=[], progress_bar_callback=None, current_epoch=0
    )
    module = SimpleNamespace(global_step=0, cfg=SimpleNamespace(data=SimpleNamespace(clip_len=8)))
    heldout.on_train_start(trainer, module)
    max_time = clock() + train_s  # trainer.max_time
    while not trainer.should_stop and clock() < max_time:
        clock.advance(BATCH_S * slow)
        module.global_step += 3  # 3 optimizer steps per batch
        heldout.on_train_batch_end(trainer, module, None, {}, 0)
        stop.on_train_batch_end(trainer)
    live.end()
    final = live.final_plan()
    live.adapted.extend(final.notes(FRAMES, len(SEQS)))
    live.begin("the final evaluation", final.predicted_s)
    clock.advance(final_cost(final, slow, costs, final_slow))
    live.end()
    return live, final, module.global_step, heldout, said


def test_a_three_times_slower_machine_keeps_the_budget(monkeypatch):
    live, final, steps, heldout, said = run_slowed(monkeypatch, slow=3.0, minutes=6, fresh=False)
    kept, text = live.report()
    assert live.elapsed_s() <= 1.1 * 6 * 60 and kept, text
    assert steps > 40  # most of the budget still trains
    assert live.slowdown == pytest.approx(3.0)  # measured before the first batch, not assumed
    # what it gave up to keep the budget is said at the end
    assert "to keep the budget" in text and live.adapted


def test_a_fresh_world_on_a_three_times_slower_machine(monkeypatch):
    live, final, steps, heldout, said = run_slowed(monkeypatch, slow=3.0, minutes=20, fresh=True)
    kept, text = live.report()
    assert live.elapsed_s() <= 1.1 * 20 * 60 and kept, text
    assert steps > 100 and len(heldout.points) >= 1  # held-out points still happen, shortened if need be


def test_the_plan_machine_runs_the_full_evaluation(monkeypatch):
    live, final, steps, heldout, said = run_slowed(monkeypatch, slow=1.0, minutes=10, fresh=False)
    kept, text = live.report()
    assert kept and final.frames is None and final.kiss_icp and final.probes
    assert heldout.points and not heldout.stopped and not heldout.dropped


def test_a_machine_that_slows_down_during_the_final_evaluation_reports_the_overrun(monkeypatch):
    live, final, steps, heldout, said = run_slowed(monkeypatch, slow=3.0, minutes=6, fresh=False, final_slow=12.0)
    kept, text = live.report()
    assert not kept
    over = live.elapsed_s() - 6 * 60 - margin_s(6)
    assert f"EXCEEDED by {over / 60:.1f} min" in text
    assert "the final evaluation took" in text  # the cause: the phase that ran over its plan


def test_a_very_slow_machine_shortens_the_final_evaluation(monkeypatch):
    live, final, steps, heldout, said = run_slowed(monkeypatch, slow=8.0, minutes=10, fresh=False)
    kept, text = live.report()
    assert kept, text
    assert not final.kiss_icp and (final.frames is None or final.frames >= MIN_FINAL_FRAMES)
    assert "KISS-ICP was left out" in text
    # whole sequences before shortened ones: a shortened path may hold no 100 m segment for t_rel
    assert final.sequences == 1 and final.frames is None and "scored 1 of the 2 held-out sequences" in text


def test_a_held_out_point_slower_than_its_share_is_stopped_after_its_first_chunk(monkeypatch):
    clock = SlowClock()
    budget = plan_budget(10, 0, 0, 598, 600, kiss_icp=False)
    live = LiveBudget(budget, 600, 2, False, clock=clock)
    live.begin_training(budget.train_s)
    live.measured_eval(8, 8 * 0.04)  # as measured before training ...
    frames = live.heldout_point(2)
    assert frames is not None
    # ... but the machine got 20x slower since: the point would eat far more than its share
    assert live.point_too_slow(8, 2 * (frames - 1), 8 * 0.8, frames)
    assert not live.point_too_slow(8, 2 * (frames - 1), 8 * 0.04, frames)


def test_the_demo_trains_and_evaluates_on_the_thread_rule_unless_told(tmp_path):
    from dvlo4d.demo import DemoPlan, demo_config

    plan = DemoPlan(tmp_path / "demo", minutes=6)
    assert demo_config(plan, progress=False).trainer.cpu_threads == 0  # demo.yaml's count gives way to the rule
    assert demo_config(plan, progress=False, overrides=["trainer.cpu_threads=2"]).trainer.cpu_threads == 2
