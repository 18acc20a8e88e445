"""``dvlo4d demo``: the whole pipeline on the built-in synthetic world, on a CPU, in minutes.

1. a synthetic KITTI-layout world: training sequences and held-out sequences of another seed;
2. clip shards (training) and sequence shards (held-out);
3. the tiny DVLO4D network trained within the time budget (``conf/experiment/demo.yaml``: tiny.yaml
   with the schedule compressed into minutes; ``trainer.max_time``);
4. the held-out sequences evaluated with the memory banks over the whole sequence, next to the
   zero-motion and mean-velocity baselines (the mean velocity of the TRAINING sequences) and
   KISS-ICP (a classical LiDAR odometry, the extra ``dvlo4d[baselines]``; skipped without it);
   they are also scored at points during training (TensorBoard ``val/...``, one console line each);
5. the pair probes of :mod:`dvlo4d.evaluation.probe` on held-out pairs (identical and reversed pairs: does
   the network measure motion or guess it from one frame?);
6. a summary: the table, where the plots, TensorBoard logs and checkpoints are, what next.

Re-running reuses the world, the shards and a finished training run (``--retrain`` trains again).
``--minutes`` bounds the whole run (:mod:`dvlo4d.demo.budget`): it ends within the budget plus
max(1 min, 10 %), or refuses at once, saying what it cannot fit. The plan follows the speed the
run measures (:class:`dvlo4d.demo.budget.LiveBudget`): on a busy machine held-out points during
training are shortened or dropped, training stops earlier, the final evaluation scores what fits;
the last line says what was changed, and an overrun by how much and why.

Threads: the demo trains and evaluates on the threads of :mod:`dvlo4d.runtime.threads` (``demo.yaml``'s
``trainer.cpu_threads: 0``, the rule; ``trainer.cpu_threads=N`` as an override of the command
line sets N). Progress: Lightning's bar on a terminal, else a line every ~30 s of
training (:class:`dvlo4d.training.runtime_callbacks.ProgressLines`) and every ~10 s of evaluation.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from dvlo4d.demo.plan import DONE_MARKER, DemoPlan, make_shards, make_world, training_mean_translation
from dvlo4d.demo.summary import log_final_point, print_probes, summarize, trained_note
from dvlo4d.errors import ConfigError
from dvlo4d.runtime.provenance import machine

DEMO_CONFIG = Path(__file__).resolve().parent.parent / "conf" / "experiment" / "demo.yaml"  # packaged


def run_probes(plan: DemoPlan, ckpt: Path, sequences: list[str] | None = None):
    """:func:`dvlo4d.evaluation.probe.probe_pairs` on three stretches of every held-out sequence
    (of ``sequences``, when given)."""
    from dvlo4d.checkpoint import load_trained
    from dvlo4d.data.shards import ShardSet
    from dvlo4d.evaluation.evaluate import eval_transform, shard_source
    from dvlo4d.evaluation.probe import probe_pairs

    module = load_trained(ckpt)
    shards = ShardSet(plan.heldout_shards)
    clips = []
    for seq in sequences or plan.heldout_sequences:
        source = shard_source(shards, seq)
        n = plan.probe_frames
        for first in np.linspace(0, source.num_frames - n, 3).astype(int):
            clips.append(source.read(int(first), int(first) + n - 1))
    return probe_pairs(module, clips, eval_transform(module, "10hz", None))


def decay_interval(minutes: float) -> int:
    """Epochs between lr decays for a ``minutes`` budget: the demo's anneal (x0.8 per decay,
    ``demo.yaml``) spread over the budget, tuned on 2 cores (~1 epoch per minute of the demo
    world) where 20 minutes anneal well with a decay every epoch."""
    return max(1, round(minutes / 20))


def demo_config(
    plan: DemoPlan, progress: bool = True, overrides: list[str] | None = None, config: str | Path = DEMO_CONFIG
):
    """The demo's training config (``config``, by default ``conf/experiment/demo.yaml``) on the
    plan's world: its shards and sequences, run folder, seed and the budget's lr anneal
    (:func:`decay_interval`), then the user's ``overrides``. Lightning's validation is off: the
    demo and ``dvlo4d bench learning`` score the held-out sequences themselves."""
    from dvlo4d.config import load_config

    return load_config(
        config,
        [
            f"data.train_shards={plan.train_shards}",
            f"data.val_shards={plan.heldout_shards}",
            f"data.test_shards={plan.heldout_shards}",
            f"data.train_sequences=[{','.join(plan.train_sequences)}]",
            f"data.val_sequences=[{','.join(plan.heldout_sequences)}]",
            f"data.test_sequences=[{','.join(plan.heldout_sequences)}]",
            f"run.root={plan.out / 'runs'}",
            "run.name=demo",
            f"run.seed={plan.seed}",
            "trainer.max_epochs=1000",
            "trainer.check_val_every_n_epoch=1000",
            "trainer.log_every_n_steps=1",
            f"trainer.enable_progress_bar={progress}",
            f"optim.decay_every_epochs={decay_interval(plan.minutes)}",
            *(overrides or []),
        ],
    )


def _hms(seconds: float) -> str:
    s = max(int(seconds), 30)
    return f"00:{s // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def train_within(cfg, plan: DemoPlan, train_s: float, live, progress: bool):
    """``fit`` for ``train_s`` seconds (``trainer.max_time``) with the demo's dashboards: held-out
    evaluation points, the budget on the progress bar, the tally of what was trained. ``live`` (a
    :class:`dvlo4d.demo.budget.LiveBudget`) measures the machine as training runs: held-out
    points are shortened or dropped, and training stops earlier when the final evaluation at the
    measured speed would no longer fit."""
    from dvlo4d.config import replaced
    from dvlo4d.demo.budget import heldout_points_s
    from dvlo4d.demo.dashboard import BudgetProgressBar, BudgetStop, HeldoutEvaluation, TrainingTally
    from dvlo4d.training.train import fit

    tally = TrainingTally()
    heldout = HeldoutEvaluation(
        plan.heldout_shards,
        plan.heldout_sequences,
        heldout_points_s(train_s, plan.minutes),
        train_s,
        tally,
        expected_eval_s=live.plan.network_eval_s,
        live=live,
    )
    live.begin_training(train_s)
    stop = BudgetStop(live.deadline, live.final_reserve_s, clock=live.clock)
    callbacks = [tally, heldout, stop]
    callbacks += [BudgetProgressBar(time.monotonic() + train_s)] if progress else []
    cfg = replaced(cfg, trainer={"max_time": _hms(train_s)})
    trainer, module = fit(cfg, extra_callbacks=callbacks)
    live.end()
    heldout.calibrate(module)  # the machine's speed now, for the final evaluation's plan
    if stop.stopped_early and live.train_end is not None:
        live.adapted.append(
            f"training stopped {max(live.train_end - stop.stopped_at, 0):.0f} s early (the final "
            f"evaluation at the measured {live.rate:.2f} s per pair needs ~{live.final_reserve_s():.0f} s)"
        )
    return trainer, tally.tally


def run_demo(
    out: str | Path = "demo_out",
    minutes: float = 10.0,
    seed: int = 0,
    retrain: bool = False,
    overrides: list[str] | None = None,
    plan: DemoPlan | None = None,
    progress: bool = True,
    clock=time.monotonic,
    whole_process: bool = False,
) -> dict:
    """Run the demo; returns (and writes to ``out/demo_summary.json``) the headline figures.
    ``clock``: the budget's clock (tests slow it down); ``whole_process``: the budget started
    with the process (``dvlo4d demo``: the imports and ``demo.sh``'s checks count too)."""
    from dvlo4d.demo.budget import LiveBudget, check_left, plan_budget, planned_steps
    from dvlo4d.evaluation.baselines import kiss_icp_available
    from dvlo4d.evaluation.evaluate import evaluate
    from dvlo4d.evaluation.report import format_table
    from dvlo4d.runtime.progress import is_terminal
    from dvlo4d.training.train import run_dir

    start = clock()
    if whole_process and clock is time.monotonic:  # the promise covers the whole command
        from dvlo4d.runtime.threads import process_age_s

        start -= process_age_s()
    plan = plan or DemoPlan(Path(out), minutes=minutes, seed=seed)
    plan.out.mkdir(parents=True, exist_ok=True)
    cfg = demo_config(plan, progress, overrides)
    if str(cfg.trainer.devices) not in ("1", "auto") or str(cfg.trainer.strategy).startswith("ddp"):
        # a DDP child re-runs this command from the top (world, run folder, evaluation): not for the demo
        raise ConfigError(
            "the demo trains in one process; train on several ranks with dvlo4d fit or "
            "dvlo4d bench learning (trainer.devices=2 trainer.strategy=ddp)"
        )
    root = run_dir(cfg)
    marker = root / DONE_MARKER
    training = retrain or not marker.is_file()
    kiss = kiss_icp_available()
    heldout_frames = len(plan.heldout_sequences) * plan.heldout_frames
    budget = plan_budget(
        plan.minutes,
        plan.world_frames_todo(),
        plan.shard_frames_todo(),
        heldout_frames - len(plan.heldout_sequences),
        heldout_frames,
        kiss,
    )
    print(f"[demo] {budget.summary()}" + ("" if training else "; training reused (--retrain trains again)"))
    live = LiveBudget(budget, heldout_frames, len(plan.heldout_sequences), kiss, clock=clock, start=start)
    if budget.world_s:
        live.begin("the world", budget.world_s)
    make_world(plan, progress)
    if budget.world_s:
        live.end()
    if budget.shards_s:
        live.begin("the shards", budget.shards_s)
    make_shards(plan, int(cfg.data.clip_len))
    if budget.shards_s:
        live.end()
    if training:
        train_s = check_left(plan.minutes, live.elapsed_s(), budget.final_s)
        print(
            f"[demo] training the tiny DVLO4D on CPU for {train_s / 60:.1f} min "
            f"(TensorBoard: tensorboard --logdir {root})"
        )
        if root.exists():  # an earlier (re)train: fit refuses to overwrite a run, the demo starts over
            print(f"[demo] removing the earlier training run {root}")
            shutil.rmtree(root)
        trainer, tally = train_within(cfg, plan, train_s, live, progress)
        marker.write_text(
            json.dumps(
                {
                    "epochs": trainer.current_epoch,
                    "global_step": trainer.global_step,
                    "minutes": plan.minutes,
                    "trained": {**tally.as_dict(), "planned_steps": planned_steps(budget.train_s), **machine()},
                }
            )
        )
        print(f"[demo] trained {tally.sentence()}")
    trained = json.loads(marker.read_text()).get("trained", {})
    ckpt = root / "checkpoints" / "last.ckpt"
    final = live.final_plan()
    notes = final.notes(plan.heldout_frames, len(plan.heldout_sequences))
    live.adapted.extend(notes)
    scored = plan.heldout_sequences[: final.sequences or len(plan.heldout_sequences)]
    print(
        f"[demo] evaluating {ckpt} on the held-out sequences {', '.join(scored)} "
        f"(~{final.predicted_s:.0f} s at {live.rate:.3f} s per pair, {live.left_s():.0f} s left"
        + (f"; {', '.join(notes)}" if notes else "")
        + ")"
    )
    live.begin("the final evaluation", final.predicted_s)
    methods = evaluate(
        ckpt,
        scored,
        plan.eval_dir,
        shards=plan.heldout_shards,
        baselines=("zero-motion", "mean-velocity", "kiss-icp"),
        baseline_translation=training_mean_translation(plan),
        progress=progress or not is_terminal(),
        threads=int(cfg.trainer.cpu_threads),
        frames=final.frames,
        kiss_icp=final.kiss_icp,
    )
    if training:  # a re-run without training has logged its final point already
        log_final_point(root, methods[0], plan)
    probe = run_probes(plan, ckpt, scored) if final.probes else None
    live.end()
    kept, budget_line = live.report()
    summary = summarize(
        methods,
        plan,
        root,
        live.elapsed_s(),
        probe.as_dict() if probe else None,
        trained,
        {
            "kept": kept,
            "report": budget_line,
            "adapted": list(live.adapted),
            "phases": {
                p.name: {"planned_s": round(p.planned_s, 1), "actual_s": round(p.actual_s, 1)} for p in live.phases
            },
        },
    )
    print("\n" + format_table(methods) + "\n")
    again = f"dvlo4d demo --out {plan.out} --seed {plan.seed}"
    print(trained_note(trained, probe is None or (probe.registers and probe.registers_yaw), again, plan.minutes))
    print(
        f"mean t_rel: DVLO4D {summary['t_rel_mean']:.2f} %  vs  mean velocity {summary['mean_velocity_t_rel_mean']:.2f} %"
        f"  (ratio {summary['ratio_to_mean_velocity']:.3f}; the target is <= 0.2"
        f"{'' if summary['passed'] else ': NOT reached'})"
    )
    if probe is None:
        print("pair probes: left out (no time left in the budget)")
    else:
        print_probes(probe)
    print(f"\n[demo] {budget_line}")
    print(
        f"plots and tables: {plan.eval_dir}   checkpoints: {root / 'checkpoints'}   "
        f"TensorBoard: tensorboard --logdir {root}"
    )
    print(
        "next, on real KITTI: dvlo4d shards --kitti-root /data/kitti --sequences 00-06 --out shards/kitti_train; "
        "dvlo4d shards --kitti-root /data/kitti --sequences 07-10 --kind sequences --out shards/kitti_val; "
        "dvlo4d fit --config kitti_solver (see README)"
    )
    return summary
