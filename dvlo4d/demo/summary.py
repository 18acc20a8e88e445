"""What the demo prints and keeps at its end: the pair probes' lines, the note on how much was
trained, the final table as the last held-out point in TensorBoard, and ``demo_summary.json``."""

from __future__ import annotations

import json
import math
from pathlib import Path

from dvlo4d.data import kitti
from dvlo4d.demo.budget import HELDOUT_SHARE
from dvlo4d.demo.plan import DONE_MARKER, DemoPlan
from dvlo4d.runtime.files import json_ready, write_json


def print_probes(probe) -> None:
    print(
        f"pair probes ({probe.pairs} held-out pairs, each alone, LiDAR x): forward {probe.forward:+.2f} m "
        f"(truth {probe.true_forward:+.2f}, corr {probe.forward_corr:.2f}); the same pairs reversed "
        f"{probe.reversed_forward:+.2f} m (truth {-probe.true_forward:+.2f}); a frame paired with itself "
        f"|t| = {probe.identical_translation:.2f} m (truth 0)"
        + (
            ""
            if probe.registers
            else ": the network guesses motion from single frames rather than "
            "measuring it (see dvlo4d/evaluation/probe.py)"
        )
    )
    print(
        f"yaw of the same pairs: spread {probe.yaw_std:.2f} deg/frame (truth {probe.true_yaw_std:.2f}), "
        f"correlation with the truth {probe.yaw_corr:.2f}, reversed {probe.reversed_yaw_corr:.2f}; "
        f"a frame paired with itself turns {probe.identical_yaw:.2f} deg (truth 0)"
        + ("" if probe.registers_yaw else ": rotation is not measured from the pair")
    )


def trained_note(trained: dict, registered: bool, again: str = "dvlo4d demo", minutes: float = 10.0) -> str:
    """The console line beside the table: how much was trained, and whether that can mean anything
    (``registered``: the pair probes found translation and yaw measured from the pair). A run that
    trained less than half of the steps its budget planned (``trained['planned_steps']``, a slow
    or busy machine) says so and prints the command (``again`` with ``--retrain --minutes``,
    ``minutes`` this run's) whose training would reach them at this run's rate."""
    if not trained:
        return "trained: unknown (a run from before the demo counted its training; --retrain trains again)"
    steps = trained["optimizer_steps"]
    line = f"trained: {steps} optimizer steps, {trained['epochs']:.2f} epochs, {trained['pairs']} frame pairs in {trained['train_s'] / 60:.1f} min"
    if trained["train_s"] > 0:
        line += f" ({trained['pairs'] / trained['train_s']:.1f} pairs/s"
        line += f" on {trained['cpu']}, {trained['torch_threads']} torch threads)" if "cpu" in trained else ")"
    planned = trained.get("planned_steps", 0)
    if steps < 0.5 * planned:
        rate = steps / trained["train_s"] if steps and trained["train_s"] > 0 else 0.0
        more = (planned - steps) / rate / (1.0 - HELDOUT_SHARE) / 60.0 if rate else math.inf
        line += f"  -- SHORT: the budget planned ~{planned} steps (this machine trained {rate:.2f} steps/s)"
        if math.isfinite(more):
            line += f"; for the planned result: {again} --retrain --minutes {math.ceil(minutes + more)}"
    if not registered:
        line += (
            "  -- TOO SHORT TO MEAN MUCH: the pair probes below find that the network does not yet measure "
            "the motion of a pair (translation and yaw), so the DVLO4D row shows what it guesses "
            "(give more --minutes)"
        )
    return line


def log_final_point(root: Path, main, plan: DemoPlan) -> None:
    """The final table's DVLO4D row as the last held-out point in TensorBoard (same tags)."""
    from dvlo4d.data.kitti import read_poses
    from dvlo4d.demo.dashboard import HeldoutScores, log_heldout
    from dvlo4d.training.train import tensorboard_logger

    step = json.loads((root / DONE_MARKER).read_text()).get("global_step", 0)
    trajectories = {
        s: (kitti.open_sequence(plan.kitti_root, s).poses, read_poses(plan.eval_dir / "poses" / f"{s}.txt"))
        for s in main.sequences
    }
    scores = HeldoutScores(
        int(step),
        {s: m.kitti.t_rel for s, m in main.sequences.items()},
        {s: m.kitti.r_rel for s, m in main.sequences.items()},
        {s: m.rpe.trans_rmse for s, m in main.sequences.items()},
        main.mean_t_rel,
        main.mean_r_rel,
        trajectories,
    )
    logger = tensorboard_logger(root)  # the run's own TensorBoard run, beside its training scalars
    log_heldout([logger], scores)
    logger.finalize("success")
    print(scores.line(f"final, step {step}"))


def summarize(
    methods: list,
    plan: DemoPlan,
    root: Path,
    elapsed_s: float,
    probe: dict | None = None,
    trained: dict | None = None,
    budget: dict | None = None,
) -> dict:
    """Headline figures of the demo, written to ``out/demo_summary.json``."""
    by_name = {m.name: m for m in methods}
    main = methods[0]
    mv = next(m for n, m in by_name.items() if "velocity" in n.lower())
    zero = next(m for n, m in by_name.items() if "zero" in n.lower())
    summary = {
        "t_rel_mean": main.mean_t_rel,
        "r_rel_mean": main.mean_r_rel,
        "mean_velocity_t_rel_mean": mv.mean_t_rel,
        "zero_motion_t_rel_mean": zero.mean_t_rel,
        "ratio_to_mean_velocity": main.mean_t_rel / mv.mean_t_rel,
        "target_ratio": 0.2,
        "passed": bool(main.mean_t_rel <= 0.2 * mv.mean_t_rel),
        "sequences": {s: {"t_rel": m.kitti.t_rel, "r_rel": m.kitti.r_rel} for s, m in main.sequences.items()},
        "pair_probe": probe,
        "trained": trained or None,
        "kiss_icp_t_rel_mean": next((m.mean_t_rel for m in methods if m.name == "KISS-ICP"), None),
        "elapsed_s": round(elapsed_s, 1),
        "budget": budget,
        "run_dir": str(root),
        "eval_dir": str(plan.eval_dir),
    }
    write_json(plan.out / "demo_summary.json", json_ready(summary), indent=2)
    return summary
