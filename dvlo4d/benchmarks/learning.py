"""``dvlo4d bench learning``: the demo's learning curve, by training time and by optimizer step.

Trains the demo recipe (``conf/experiment/demo.yaml`` unless ``--config``) on the demo world for
``--minutes`` of *training* time and scores held-out sequences at ``--points`` evenly spaced
moments (plus the untrained start). Each point: optimizer steps, training pairs seen, training
pairs/s (loader, checkpoints and logging included: wall time of the training loop), held-out
t_rel per sequence and mean, its ratio to the mean-velocity baseline, and the pair probes of
:mod:`dvlo4d.evaluation.probe`. The time spent scoring is not charged to the training budget.

Two held-out sets, so that recipes are never tuned on the figure that is reported:

* ``--heldout validation`` (default): sequences 32 and 33 (the styles of 20 and 21) of a world of its own seed (the demo
  world's seed + 2000), for decisions;
* ``--heldout demo``: the demo's held-out sequences 20 and 21 (seed + 1000), the reported figure.

Writes ``<out>/curve.json`` and ``<out>/curve.png`` and prints the JSON. ``--compare A.json B.json
...`` draws saved curves on one PNG instead of training (e.g. the final recipe against main's).
The world (``--world``, reused across runs) costs ~2 minutes to generate the first time.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvlo4d.runtime.files import json_ready, write_json

NAME = "learning"
HELP = "learning curve of the demo recipe: held-out t_rel ratio and probes vs training minutes and steps"

EXAMPLES = (
    "dvlo4d bench learning --minutes 10 --out bench_learning              # decisions: the validation world",
    "dvlo4d bench learning --heldout demo --out bench_demo                # the reported figure: held-out 20/21",
    "dvlo4d bench learning --out bench_ddp trainer.devices=2 trainer.strategy=ddp trainer.cpu_threads=1",
    "dvlo4d bench learning --compare bench_learning/curve.json bench_demo/curve.json --out cmp",
)

VALIDATION_SEQUENCES = ["32", "33"]  # boulevard and urban, the styles of the held-out 20 and 21
VALIDATION_SEED_OFFSET = 2000  # the demo's held-out world uses +1000, its training world +0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=10.0, help="training time budget in minutes")
    p.add_argument("--points", type=int, default=5, help="scored points after the start")
    p.add_argument("--config", default=None, help="experiment YAML (default: conf/experiment/demo.yaml)")
    p.add_argument("--out", default="bench_learning", help="output folder")
    p.add_argument("--world", default="demo_world", help="folder of the synthetic worlds, reused across runs")
    p.add_argument(
        "--heldout",
        choices=("validation", "demo"),
        default="validation",
        help="scored sequences: the validation world (decisions) or the demo's held-out ones",
    )
    p.add_argument("--seed", type=int, default=0, help="training seed run.seed (the worlds keep seed 0)")
    p.add_argument("--label", default=None, help="name of the curve in plots (default: the --out folder's name)")
    p.add_argument(
        "--compare",
        nargs="+",
        default=None,
        metavar="JSON",
        help="plot saved curve.json files together into <out>/compare.png; no training (default: train)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="dotted key=value config overrides, e.g. data.batch_size=4")


# ----------------------------------------------------------------------------- held-out scoring


@dataclass
class HeldOut:
    """Labelled held-out sequences scored along the curve."""

    name: str
    shards: Path
    sequences: list[str]
    mean_velocity_t_rel: float  # mean over the sequences, the training sequences' mean step
    zero_motion_t_rel: float


def heldout_set(plan: Any, which: str, progress: bool) -> HeldOut:
    """The demo's held-out sequences, or the validation world (generated on first use)."""
    from dvlo4d.data import kitti
    from dvlo4d.data.shards import WriteConfig, write_shards
    from dvlo4d.data.synth import generate_dataset
    from dvlo4d.demo.plan import claim_world, have_sequence, training_mean_translation
    from dvlo4d.evaluation.report import evaluate_method
    from dvlo4d.evaluation.trajectories import MEAN_VELOCITY, ZERO_MOTION, reference_baselines

    if which == "demo":
        shards, sequences = plan.heldout_shards, list(plan.heldout_sequences)
    else:
        sequences = list(VALIDATION_SEQUENCES)
        shards = plan.out / "shards" / f"validation_{'_'.join(sequences)}"
        todo = [s for s in sequences if not have_sequence(plan.kitti_root, s, plan.heldout_frames)]
        if todo:
            claim_world(plan)
            seed = plan.seed + VALIDATION_SEED_OFFSET
            print(f"[bench learning] generating validation sequences {', '.join(todo)} (seed {seed})")
            generate_dataset(
                plan.kitti_root,
                preset=plan.preset,
                sequences=tuple(todo),
                frames=plan.heldout_frames,
                seed=seed,
                progress=progress,
            )
        if not (shards / "manifest.json").is_file():
            write_shards(WriteConfig(str(plan.kitti_root), sequences, str(shards), kind="sequences"), progress=False)
    gts = {s: kitti.open_sequence(plan.kitti_root, s).poses for s in sequences}
    refs = reference_baselines(gts, training_mean_translation(plan))
    scores = {
        name: evaluate_method(name, {s: (gts[s], refs[name][s]) for s in sequences})
        for name in (MEAN_VELOCITY, ZERO_MOTION)
    }
    return HeldOut(which, shards, sequences, scores[MEAN_VELOCITY].mean_t_rel, scores[ZERO_MOTION].mean_t_rel)


def sequence_sources(held: HeldOut) -> dict[str, Any]:
    """The shard source of each sequence of ``held``."""
    from dvlo4d.data.shards import ShardSet
    from dvlo4d.evaluation.evaluate import shard_source

    shards = ShardSet(held.shards)
    return {s: shard_source(shards, s) for s in held.sequences}


def score_sequences(module: Any, held: HeldOut, sources: dict[str, Any] | None = None) -> dict:
    """Held-out t_rel (%) / r_rel (deg/100 m) per sequence and their means, the memory carried
    over each whole sequence as ``dvlo4d evaluate`` does, the ratio of the mean t_rel to mean
    velocity's and the mean translation error per pair (m, LiDAR frame). ``module``: anything with ``cfg`` and ``net`` (the net is put in eval mode)."""
    from dvlo4d.evaluation.evaluate import eval_transform, predict_sequence
    from dvlo4d.evaluation.report import evaluate_method
    from dvlo4d.evaluation.trajectories import lidar_relative_to_cam_trajectory

    transform = eval_transform(module, "10hz", None)
    results, pair_err = {}, {}
    for seq, src in (sources or sequence_sources(held)).items():
        rel, gt_rel = predict_sequence(module, src, transform, int(module.cfg.data.clip_len), progress=False)
        pair_err[seq] = float(np.linalg.norm(rel[:, :3, 3] - gt_rel[:, :3, 3], axis=1).mean())  # m per pair
        gt = lidar_relative_to_cam_trajectory(gt_rel, src.Tr)
        results[seq] = (gt, lidar_relative_to_cam_trajectory(rel, src.Tr, start=gt[0]))
    m = evaluate_method("DVLO4D", results)
    return {
        "t_rel": {s: q.kitti.t_rel for s, q in m.sequences.items()},
        "r_rel": {s: q.kitti.r_rel for s, q in m.sequences.items()},
        "t_rel_mean": m.mean_t_rel,
        "r_rel_mean": m.mean_r_rel,
        "ratio": m.mean_t_rel / held.mean_velocity_t_rel,
        # the mean translation error of a pair (m): short-range, defined on sequences under 100 m
        "t_err_pair": pair_err,
        "t_err_pair_mean": float(np.mean(list(pair_err.values()))),
    }


def make_scorer(held: HeldOut, probe_frames: int = 21) -> Callable[[Any], dict]:
    """``score(module) -> figures`` of a module in training: :func:`score_sequences` and the pair
    probes on three stretches per sequence. Restores training mode."""
    from dvlo4d.evaluation.evaluate import eval_transform
    from dvlo4d.evaluation.probe import probe_pairs

    sources = sequence_sources(held)
    clips = [
        src.read(int(a), int(a) + probe_frames - 1)
        for src in sources.values()
        for a in np.linspace(0, src.num_frames - probe_frames, 3).astype(int)
    ]

    def score(module: Any) -> dict:
        was_training = module.training
        try:
            figures = score_sequences(module, held, sources)
            probe = probe_pairs(module, clips, eval_transform(module, "10hz", None))
        finally:
            module.train(was_training)
        return figures | {"probe": probe.as_dict()}

    return score


# ----------------------------------------------------------------------------- the callback


def _lightning_callback():
    import lightning as L

    class LearningCurve(L.Callback):
        """Scores the module at fixed amounts of training time and stops at the budget.

        Training time = wall time since the start of training minus the time spent scoring, so
        the loader, checkpoints and logging count and the evaluation does not."""

        def __init__(self, budget_s: float, points: int, score: Callable[[Any], dict]):
            self.budget_s, self.score = float(budget_s), score
            self.marks = [self.budget_s * (k + 1) / points for k in range(points)]
            self.points: list[dict] = []
            self._t0 = self._paused = 0.0
            self._pairs = 0

        def training_s(self) -> float:
            return time.perf_counter() - self._t0 - self._paused

        def on_train_start(self, trainer, pl_module) -> None:
            self._t0, self._paused = time.perf_counter(), 0.0
            self._record(trainer, pl_module)

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            # pairs of every rank; under DDP rank 0's clock decides for all (no rank stops alone)
            self._pairs += batch.clips * batch.pairs * trainer.world_size
            due = len(self.points) <= len(self.marks) and self.training_s() >= self.marks[len(self.points) - 1]
            if trainer.strategy.broadcast(due, src=0):
                self._record(trainer, pl_module)
            if trainer.strategy.broadcast(self.training_s() >= self.budget_s, src=0):
                trainer.should_stop = True

        def on_train_end(self, trainer, pl_module) -> None:
            if len(self.points) <= len(self.marks):  # stopped before the budget (max_epochs): score the end
                self._record(trainer, pl_module)

        def _record(self, trainer, pl_module) -> None:
            """Score on rank 0 (every rank holds the same weights); the others wait at the next step."""
            if trainer.global_rank != 0:
                self.points.append({})
                return
            train_s = self.training_s()
            tic = time.perf_counter()
            figures = self.score(pl_module)
            point = {
                "minutes": round(train_s / 60, 3),
                "steps": int(trainer.global_step),
                "epochs": int(trainer.current_epoch),
                "pairs_seen": self._pairs,
                "pairs_per_s": round(self._pairs / train_s, 2) if train_s > 0 else None,
                **figures,
                "eval_s": round(time.perf_counter() - tic, 1),
            }
            self.points.append(point)
            self._paused += time.perf_counter() - tic
            probe = point["probe"]
            print(
                f"[bench learning] {point['minutes']:.2f} min, {point['steps']} steps, {self._pairs} pairs: "
                f"t_rel {point['t_rel_mean']:.2f} % (ratio {point['ratio']:.3f}), probes forward corr "
                f"{probe['forward_corr']:.2f} reversed {probe['reversed_forward']:+.2f} m, yaw corr "
                f"{probe['yaw_corr']:.2f}",
                flush=True,
            )

    return LearningCurve


# ----------------------------------------------------------------------------- plots


def plot_curves(curves: dict[str, dict], path: Path) -> Path:
    """Ratio to mean velocity and probe correlations against training minutes and optimizer steps."""
    from dvlo4d.evaluation.viz import new_figure, save_figure

    fig = new_figure((11.0, 7.5))
    axes = [[fig.add_subplot(2, 2, 1 + r * 2 + c) for c in range(2)] for r in range(2)]
    for i, (label, curve) in enumerate(curves.items()):
        pts = curve["points"]
        color = f"C{i}"
        for c, xkey in enumerate(("minutes", "steps")):
            x = [p[xkey] for p in pts]
            axes[0][c].plot(x, [p["ratio"] for p in pts], "o-", color=color, label=label)
            axes[1][c].plot(x, [p["probe"]["forward_corr"] for p in pts], "o-", color=color, label=f"{label}: forward")
            axes[1][c].plot(x, [p["probe"]["yaw_corr"] for p in pts], "s--", color=color, label=f"{label}: yaw")
    zero = {
        round(c["zero_motion_t_rel"] / c["mean_velocity_t_rel"], 3)
        for c in curves.values()
        if c.get("zero_motion_t_rel") and c.get("mean_velocity_t_rel")
    }
    for c, xlabel in enumerate(("training minutes", "optimizer steps")):
        axes[0][c].axhline(1.0, color="grey", lw=0.8, label="mean velocity")
        for z in sorted(zero):
            axes[0][c].axhline(z, color="grey", lw=0.8, ls="--", label=f"zero motion ({z:.2f})")
        axes[0][c].axhline(0.2, color="green", lw=0.8, ls=":", label="target 0.2")
        axes[0][c].set_ylabel("held-out t_rel / mean velocity")
        axes[1][c].axhline(0.0, color="grey", lw=0.8)
        axes[1][c].set_ylabel("probe correlation with the truth")
        for r in range(2):
            axes[r][c].set_xlabel(xlabel)
            axes[r][c].grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    axes[1][0].legend(fontsize=7)
    heldout = {c.get("heldout", "?") for c in curves.values()}
    fig.suptitle(f"dvlo4d bench learning (held-out: {', '.join(sorted(heldout))})")
    fig.tight_layout()
    return save_figure(fig, path)


# ----------------------------------------------------------------------------- entry point


def run(args: argparse.Namespace) -> dict:
    out = Path(args.out)
    if args.compare:
        curves = {}
        for f in args.compare:
            c = json.loads(Path(f).read_text())
            curves[c.get("label") or Path(f).parent.name] = c
        png = plot_curves(curves, out / "compare.png")
        return {
            "benchmark": NAME,
            "compare": list(curves),
            "png": str(png),
            "points": {
                k: [{x: p[x] for x in ("minutes", "steps", "pairs_per_s", "ratio")} for p in c["points"]]
                for k, c in curves.items()
            },
        }
    if args.points < 1 or args.minutes <= 0:
        raise SystemExit("bench learning: --points must be >= 1 and --minutes > 0")
    from dvlo4d.config import replaced
    from dvlo4d.demo import DEMO_CONFIG, DemoPlan, demo_config, make_shards, make_world
    from dvlo4d.training.train import fit

    progress = not args.no_progress
    plan = DemoPlan(Path(args.world), minutes=args.minutes, seed=0)
    config = args.config or DEMO_CONFIG
    cfg = demo_config(
        plan, progress, [f"run.root={out / 'runs'}", f"run.seed={args.seed}", *args.overrides], config=config
    )
    make_world(plan, progress)
    make_shards(plan, int(cfg.data.clip_len))
    held = heldout_set(plan, args.heldout, progress)
    cfg = replaced(cfg, trainer={"max_time": None})
    if "LOCAL_RANK" not in os.environ:  # not in a DDP child, which re-runs this command into rank 0's run
        shutil.rmtree(out / "runs", ignore_errors=True)  # every curve trains from scratch
    curve = _lightning_callback()(args.minutes * 60, args.points, make_scorer(held))
    t0 = time.perf_counter()
    trainer, _ = fit(cfg, extra_callbacks=[curve])
    if trainer.global_rank != 0:  # a DDP child re-ran this command: rank 0 reports
        return {}
    result = {
        "benchmark": NAME,
        "label": args.label or out.name,
        "config": str(config),
        "overrides": list(args.overrides),
        "seed": args.seed,
        "minutes": args.minutes,
        "heldout": held.name,
        "sequences": held.sequences,
        "mean_velocity_t_rel": held.mean_velocity_t_rel,
        "zero_motion_t_rel": held.zero_motion_t_rel,
        "wall_s": round(time.perf_counter() - t0, 1),
        "points": curve.points,
    }
    out.mkdir(parents=True, exist_ok=True)
    strict = json_ready(result)
    write_json(out / "curve.json", strict, indent=2)
    png = str(plot_curves({result["label"]: strict}, out / "curve.png"))
    return strict | {"png": png}
