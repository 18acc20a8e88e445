"""What a time-budgeted run shows while it trains: the demo's callbacks.

* :class:`TrainingTally` counts what was trained (optimizer steps, batches, clips, frame pairs,
  epochs, seconds) for the console and ``training_done.json``;
* :class:`HeldoutEvaluation` scores the held-out sequences at fixed points of the training time
  (whole sequences, memory banks carried over, the camera-0 devkit metric of ``dvlo4d evaluate``)
  and logs ``val/t_rel/<seq>``, ``val/r_rel/<seq>``, ``val/rpe_t/<seq>`` and their ``_mean`` to
  every logger and ``val/trajectory/<seq>`` figures to TensorBoard (the tag names of Lightning
  validation in ``dvlo4d fit``), with one console line per evaluation;
* :class:`BudgetProgressBar` is Lightning's bar with the time left in the budget instead of an
  epoch ETA that knows nothing of the budget.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import lightning as L
import numpy as np
from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.loggers import TensorBoardLogger


def _clock(seconds: float) -> str:
    s = max(int(round(seconds)), 0)
    return f"{s // 60}:{s % 60:02d}"


@dataclass
class Tally:
    """What a run trained."""

    optimizer_steps: int = 0
    batches: int = 0
    clips: int = 0
    pairs: int = 0  # frame pairs forwarded and back-propagated (clips x pairs per clip)
    epochs: float = 0.0  # completed epochs plus the fraction of the current one
    train_s: float = 0.0  # wall time of the training phase, held-out evaluations excluded
    eval_s: float = 0.0  # wall time of the held-out evaluations during training

    def as_dict(self) -> dict:
        return {k: round(v, 3) if isinstance(v, float) else v for k, v in asdict(self).items()}

    def sentence(self) -> str:
        return (f"{self.optimizer_steps} optimizer steps, {self.epochs:.2f} epochs, {self.pairs} frame pairs "
                f"({self.clips} clips) in {self.train_s / 60:.1f} min of training"
                + (f" (+{self.eval_s:.0f} s of held-out evaluation)" if self.eval_s else ""))


class TrainingTally(L.Callback):
    """Counts the training of one ``fit`` (``tally``); ``eval_s`` is added by :class:`HeldoutEvaluation`."""

    def __init__(self) -> None:
        self.tally = Tally()
        self._start = 0.0

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start = time.monotonic()

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        B, T = batch["rel_poses"].shape[:2]  # (B, T, 4, 4): B clips of T pairs
        t = self.tally
        t.batches += 1
        t.clips += int(B)
        t.pairs += int(B) * int(T)
        t.optimizer_steps = int(trainer.global_step)
        total = trainer.num_training_batches
        frac = (batch_idx + 1) / total if isinstance(total, (int, float)) and math.isfinite(total) and total else 0.0
        t.epochs = trainer.current_epoch + frac
        t.train_s = time.monotonic() - self._start - t.eval_s

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.tally.optimizer_steps = int(trainer.global_step)
        self.tally.train_s = time.monotonic() - self._start - self.tally.eval_s


@dataclass(frozen=True)
class HeldoutScores:
    """One held-out evaluation point."""

    step: int
    t_rel: dict[str, float]  # percent, per sequence
    r_rel: dict[str, float]  # deg / 100 m
    rpe_t: dict[str, float]  # m, RMSE of the frame-to-frame translation error
    t_rel_mean: float
    r_rel_mean: float
    trajectories: dict[str, tuple[np.ndarray, np.ndarray]]  # {seq: (gt (N, 4, 4), est (N, 4, 4))} camera 0

    def metrics(self) -> dict[str, float]:
        """Logger keys, as Lightning validation names them in ``dvlo4d fit``."""
        out = {f"val/t_rel/{s}": v for s, v in self.t_rel.items()}
        out.update({f"val/r_rel/{s}": v for s, v in self.r_rel.items()})
        out.update({f"val/rpe_t/{s}": v for s, v in self.rpe_t.items()})
        out.update({"val/t_rel_mean": self.t_rel_mean, "val/r_rel_mean": self.r_rel_mean,
                    "val/rpe_t_mean": float(np.mean(list(self.rpe_t.values()))) if self.rpe_t else math.nan})
        return out

    def line(self, when: str) -> str:
        per_seq = ", ".join(f"{s}: {v:.1f}" for s, v in self.t_rel.items())
        return f"[demo] held-out {when}: mean t_rel {self.t_rel_mean:.2f} % ({per_seq}), mean r_rel {self.r_rel_mean:.2f} deg/100 m"


def score_heldout(module: L.LightningModule, shards: str | Path, sequences: Sequence[str]) -> HeldoutScores:
    """The held-out sequences, whole, through ``module`` in eval mode (restored after), scored
    with the devkit metric in camera 0 as :func:`dvlo4d.evaluation.evaluate.evaluate` scores them."""
    from dvlo4d.data.shards import ShardSet
    from dvlo4d.evaluation.evaluate import eval_transform, predict_sequence, shard_source
    from dvlo4d.metrics import kitti_odometry_errors, mean_of_sequences, rpe
    from dvlo4d.evaluation.report import lidar_relative_to_cam_trajectory

    was_training = module.training
    shard_set = ShardSet(shards)
    transform = eval_transform(module, "10hz", None)
    errors, rpes, trajectories = {}, {}, {}
    try:
        for seq in sequences:
            source = shard_source(shard_set, seq)
            rel, gt_rel = predict_sequence(module, source, transform, int(module.cfg.data.clip_len), progress=False)
            gt = lidar_relative_to_cam_trajectory(gt_rel, source.Tr)
            est = lidar_relative_to_cam_trajectory(rel, source.Tr, start=gt[0])
            errors[seq] = kitti_odometry_errors(gt, est)
            rpes[seq] = rpe(gt, est).trans_rmse
            trajectories[seq] = (gt, est)
    finally:
        module.train(was_training)
    t_mean, r_mean = mean_of_sequences(errors)
    return HeldoutScores(int(module.global_step), {s: e.t_rel for s, e in errors.items()},
                         {s: e.r_rel for s, e in errors.items()}, rpes, t_mean, r_mean, trajectories)


def log_heldout(loggers: Sequence[Any], scores: HeldoutScores) -> None:
    """Scalars to every logger, trajectory figures (ground truth and estimate) to TensorBoard."""
    from dvlo4d.evaluation.viz import plot_trajectory

    for logger in loggers:
        logger.log_metrics(scores.metrics(), step=scores.step)
        if isinstance(logger, TensorBoardLogger):
            for seq, (gt, est) in scores.trajectories.items():
                logger.experiment.add_figure(f"val/trajectory/{seq}", plot_trajectory(gt, {"DVLO4D": est}, title=f"sequence {seq}"),
                                             global_step=scores.step)
            logger.experiment.flush()


class HeldoutEvaluation(L.Callback):
    """Held-out evaluations at ``at_s`` seconds of the training phase (at most one per batch).

    A point is skipped when less than ``1.5 x`` the last evaluation's duration (before the first:
    ``expected_eval_s``) is left before ``phase_s`` (the training budget): an evaluation must not
    push the run past its budget.
    ``say`` prints the console line (the progress bar's ``print`` keeps the bar intact)."""

    def __init__(self, shards: str | Path, sequences: Sequence[str], at_s: Sequence[float], phase_s: float,
                 tally: TrainingTally | None = None, say: Callable[[str], None] = print,
                 expected_eval_s: float = 0.0):
        self.shards, self.sequences = Path(shards), list(sequences)
        self.at_s, self.phase_s = sorted(at_s), phase_s
        self.tally, self.say = tally, say
        self.points: list[HeldoutScores] = []
        self.last_eval_s = expected_eval_s
        self.measured = False  # whether last_eval_s was measured (else the estimate)
        self._start = 0.0

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start = time.monotonic()

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        elapsed = time.monotonic() - self._start
        if not self.at_s or self.at_s[0] > elapsed:
            return
        self.at_s.pop(0)  # one point per batch at most: points that fell due together follow batch by batch
        if self.phase_s - elapsed < 1.5 * self.last_eval_s:
            return  # no time left for it within the budget
        t0 = time.monotonic()
        scores = score_heldout(pl_module, self.shards, self.sequences)
        self.last_eval_s, self.measured = time.monotonic() - t0, True
        if self.tally is not None:
            self.tally.tally.eval_s += self.last_eval_s
        self.points.append(scores)
        if trainer.is_global_zero:
            log_heldout(trainer.loggers, scores)
            bar = trainer.progress_bar_callback
            say = bar.print if isinstance(bar, TQDMProgressBar) and bar.is_enabled else self.say
            say(scores.line(f"at step {scores.step} (epoch {trainer.current_epoch}, {elapsed / 60:.1f} min; "
                            f"evaluated in {self.last_eval_s:.0f} s)"))


class BudgetStop(L.Callback):
    """Stops training at the first batch end after which ``reserve_s()`` (the final evaluation,
    re-estimated as the run measures the machine) would no longer fit before ``deadline`` (a
    ``time.monotonic()`` value): a slow or busy machine shortens training, not the budget."""

    def __init__(self, deadline: float, reserve_s: Callable[[], float]):
        self.deadline, self.reserve_s = deadline, reserve_s
        self.stopped_early = False

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        if not trainer.should_stop and time.monotonic() + self.reserve_s() >= self.deadline:
            trainer.should_stop = self.stopped_early = True


class BudgetProgressBar(TQDMProgressBar):
    """Lightning's bar, labelled with the time left in the training budget (``deadline``, a
    ``time.monotonic()`` value); the per-epoch ETA is left out: it knows nothing of the budget."""

    BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_noinv_fmt}{postfix}]"

    def __init__(self, deadline: float, **kwargs: Any):
        super().__init__(**kwargs)
        self.deadline = deadline

    def _label(self, trainer: L.Trainer) -> str:
        return f"Epoch {trainer.current_epoch} (budget: {_clock(self.deadline - time.monotonic())} left)"

    def on_train_epoch_start(self, trainer: L.Trainer, *args: Any) -> None:
        super().on_train_epoch_start(trainer, *args)
        self.train_progress_bar.set_description(self._label(trainer))

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        super().on_train_batch_end(trainer, pl_module, *args)
        self.train_progress_bar.set_description(self._label(trainer), refresh=False)
