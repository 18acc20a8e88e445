"""What a time-budgeted run shows while it trains: the demo's callbacks.

* :class:`TrainingTally` counts what was trained (optimizer steps, batches, clips, frame pairs,
  epochs, seconds) for the console and ``training_done.json``;
* :class:`HeldoutEvaluation` scores the held-out sequences at fixed points of the training time
  (whole sequences, memory banks carried over, the camera-0 devkit metric of ``dvlo4d evaluate``)
  and logs ``val/t_rel/<seq>``, ``val/r_rel/<seq>``, ``val/rpe_t/<seq>`` and their ``_mean`` to
  every logger and ``val/trajectory/<seq>`` figures to TensorBoard (the tag names of Lightning
  validation in ``dvlo4d fit``), with one console line per evaluation (and a progress line every
  ~10 s while one runs); with a :class:`dvlo4d.demo.budget.LiveBudget` it measures the
  evaluation rate before the first batch and shortens, drops or stops points to keep the budget;
* :class:`BudgetProgressBar` is Lightning's bar with the time left in the budget instead of an
  epoch ETA that knows nothing of the budget.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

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
        return (
            f"{self.optimizer_steps} optimizer steps, {self.epochs:.2f} epochs, {self.pairs} frame pairs "
            f"({self.clips} clips) in {self.train_s / 60:.1f} min of training"
            + (f" (+{self.eval_s:.0f} s of held-out evaluation)" if self.eval_s else "")
        )


class TrainingTally(L.Callback):
    """Counts the training of one ``fit`` (``tally``); ``eval_s`` is added by :class:`HeldoutEvaluation`."""

    def __init__(self) -> None:
        self.tally = Tally()
        self._start = 0.0

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start = time.monotonic()

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        B, T = batch.clips, batch.pairs  # a ClipBatch of B clips of T pairs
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
        out.update(
            {
                "val/t_rel_mean": self.t_rel_mean,
                "val/r_rel_mean": self.r_rel_mean,
                "val/rpe_t_mean": float(np.mean(list(self.rpe_t.values()))) if self.rpe_t else math.nan,
            }
        )
        return out

    def line(self, when: str) -> str:
        per_seq = ", ".join(f"{s}: {v:.1f}" for s, v in self.t_rel.items())
        return f"[demo] held-out {when}: mean t_rel {self.t_rel_mean:.2f} % ({per_seq}), mean r_rel {self.r_rel_mean:.2f} deg/100 m"


class PointStopped(Exception):
    """A held-out point stopped part-way (it ran slower than its share of the budget)."""

    def __init__(self, pairs: int, seconds: float):
        super().__init__(f"stopped after {pairs} pairs in {seconds:.1f} s")
        self.pairs, self.seconds = pairs, seconds


class _EvalThreads:
    """The evaluation's torch threads (batch 1: :mod:`dvlo4d.runtime.threads`) for a block inside
    training, the training's count restored after."""

    def __init__(self, module: L.LightningModule):
        self.module = module

    def __enter__(self) -> _EvalThreads:
        import torch

        self.before = torch.get_num_threads()
        if self.module.device.type == "cpu":
            from dvlo4d.runtime.threads import use_threads

            cfg = self.module.cfg
            use_threads(cfg.data, 1, int(cfg.trainer.cpu_threads), cameras=int(cfg.model.num_cameras))
        return self

    def __exit__(self, *exc: Any) -> None:
        import torch

        torch.set_num_threads(self.before)


def score_heldout(
    module: L.LightningModule,
    shards: str | Path,
    sequences: Sequence[str],
    frames: int | None = None,
    tick: Callable[[int, int], None] | None = None,
) -> HeldoutScores:
    """The held-out sequences (their first ``frames`` frames; None: whole) through ``module`` in
    eval mode (restored after) on the evaluation's threads, scored with the devkit metric in
    camera 0 as :func:`dvlo4d.evaluation.evaluate.evaluate` scores them. ``tick(done, total)``:
    after every chunk, the pairs done over all sequences (it may raise to stop)."""
    from dvlo4d.data.shards import ShardSet
    from dvlo4d.evaluation.evaluate import eval_transform, predict_sequence, shard_source, truncated
    from dvlo4d.metrics import mean_of_sequences

    was_training = module.training
    shard_set = ShardSet(shards)
    transform = eval_transform(module, "10hz", None)
    errors, rpes, trajectories = {}, {}, {}
    sources = [truncated(shard_source(shard_set, seq), frames) for seq in sequences]
    total = sum(s.num_frames - 1 for s in sources)
    before = [0]
    try:
        with _EvalThreads(module):
            for source in sources:
                seq = source.sequence
                on_chunk = None if tick is None else (lambda done, _n, b=before[0]: tick(b + done, total))
                rel, gt_rel = predict_sequence(
                    module, source, transform, int(module.cfg.data.clip_len), progress=False, tick=on_chunk
                )
                before[0] += len(rel)
                _score(seq, source, rel, gt_rel, errors, rpes, trajectories)
    finally:
        module.train(was_training)
    t_mean, r_mean = mean_of_sequences(errors)
    return HeldoutScores(
        int(module.global_step),
        {s: e.t_rel for s, e in errors.items()},
        {s: e.r_rel for s, e in errors.items()},
        rpes,
        t_mean,
        r_mean,
        trajectories,
    )


def _score(
    seq: str, source: Any, rel: np.ndarray, gt_rel: np.ndarray, errors: dict, rpes: dict, trajectories: dict
) -> None:
    """One sequence's devkit errors, RPE and camera-0 trajectories into the dicts."""
    from dvlo4d.evaluation.trajectories import lidar_relative_to_cam_trajectory
    from dvlo4d.metrics import kitti_odometry_errors, rpe

    gt = lidar_relative_to_cam_trajectory(gt_rel, source.Tr)
    est = lidar_relative_to_cam_trajectory(rel, source.Tr, start=gt[0])
    errors[seq] = kitti_odometry_errors(gt, est)
    rpes[seq] = rpe(gt, est).trans_rmse
    trajectories[seq] = (gt, est)


def log_heldout(loggers: Sequence[Any], scores: HeldoutScores) -> None:
    """Scalars to every logger, trajectory figures (ground truth and estimate) to TensorBoard."""
    from dvlo4d.evaluation.viz import plot_trajectory

    for logger in loggers:
        logger.log_metrics(scores.metrics(), step=scores.step)
        if isinstance(logger, TensorBoardLogger):
            for seq, (gt, est) in scores.trajectories.items():
                logger.experiment.add_figure(
                    f"val/trajectory/{seq}",
                    plot_trajectory(gt, {"DVLO4D": est}, title=f"sequence {seq}"),
                    global_step=scores.step,
                )
            logger.experiment.flush()


class HeldoutEvaluation(L.Callback):
    """Held-out evaluations at ``at_s`` seconds of the training phase (at most one per batch).

    Without ``live``: a point is skipped when less than ``1.5 x`` the last evaluation's duration
    (before the first: ``expected_eval_s``) is left before ``phase_s`` (the training budget).
    With ``live`` (a :class:`dvlo4d.demo.budget.LiveBudget`): before the first batch one chunk of
    held-out pairs measures the evaluation rate; every point is shortened, dropped or stopped
    part-way as the budget decides (:meth:`~dvlo4d.demo.budget.LiveBudget.heldout_point`,
    :meth:`~dvlo4d.demo.budget.LiveBudget.point_too_slow`) and its duration measures the rate again.
    A point running longer than ``every_s`` says its progress every ``every_s`` seconds.
    ``say`` prints the console lines (the progress bar's ``print`` keeps the bar intact)."""

    def __init__(
        self,
        shards: str | Path,
        sequences: Sequence[str],
        at_s: Sequence[float],
        phase_s: float,
        tally: TrainingTally | None = None,
        say: Callable[[str], None] = print,
        expected_eval_s: float = 0.0,
        live: Any = None,
        clock: Callable[[], float] | None = None,
        every_s: float = 10.0,
    ):
        self.shards, self.sequences = Path(shards), list(sequences)
        self.at_s, self.phase_s = sorted(at_s), phase_s
        self.tally, self.say = tally, say
        self.live = live
        self.clock = clock or (live.clock if live is not None else time.monotonic)
        self.every_s = every_s
        self.points: list[HeldoutScores] = []
        self.stopped: list[PointStopped] = []  # points stopped part-way
        self.dropped = 0
        self.last_eval_s = expected_eval_s
        self.measured = False  # whether last_eval_s was measured (else the estimate)
        self._start = 0.0

    def _say(self, trainer: L.Trainer, line: str) -> None:
        bar = trainer.progress_bar_callback
        (bar.print if isinstance(bar, TQDMProgressBar) and bar.is_enabled else self.say)(line)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start = self.clock()
        if self.live is not None and self.at_s:
            self.calibrate(pl_module)

    def calibrate(self, module: L.LightningModule) -> None:
        """One chunk of the first held-out sequence: the evaluation rate on this machine, now
        (before the first batch, and by the demo again after training: the load may change)."""
        pairs = int(module.cfg.data.clip_len)
        t0 = self.clock()
        score_heldout(module, self.shards, self.sequences[:1], frames=pairs + 1)
        self.live.measured_eval(pairs, self.clock() - t0)
        self.live.heldout_spent(self.clock() - t0)

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        elapsed = self.clock() - self._start
        if not self.at_s or self.at_s[0] > elapsed:
            return
        self.at_s.pop(0)  # one point per batch at most: points that fell due together follow batch by batch
        frames = None
        if self.live is not None:
            frames = self.live.heldout_point(len(self.at_s) + 1)
            if frames is None:
                self.dropped += 1
                return
        elif self.phase_s - elapsed < 1.5 * self.last_eval_s:
            return  # no time left for it within the budget
        t0 = self.clock()
        from dvlo4d.runtime.progress import Ticker

        ticker = Ticker(
            f"[demo] held-out point at step {pl_module.global_step}",
            None,
            "pairs",
            self.every_s,
            say=lambda line: self._say(trainer, line),
            clock=self.clock,
        )

        def tick(done: int, total: int) -> None:
            ticker.total = total
            ticker.update(done - ticker.done)
            if self.live is not None and self.live.point_too_slow(done, total, self.clock() - t0, frames or 0):
                raise PointStopped(done, self.clock() - t0)

        try:
            scores = score_heldout(pl_module, self.shards, self.sequences, frames, tick)
        except PointStopped as stop:
            self._account(stop.seconds, stop.pairs)
            self.stopped.append(stop)
            self.live.adapted.append(
                f"a held-out point at step {pl_module.global_step} was stopped after "
                f"{stop.pairs} pairs in {stop.seconds:.0f} s (slower than its share)"
            )
            self._say(
                trainer,
                f"[demo] held-out point at step {pl_module.global_step} stopped after {stop.pairs} "
                f"pairs ({stop.seconds:.0f} s): the machine evaluates slower than the budget allows",
            )
            return
        pairs = sum(len(gt) - 1 for gt, _ in scores.trajectories.values())
        self._account(self.clock() - t0, pairs)
        self.points.append(scores)
        if trainer.is_global_zero:
            log_heldout(trainer.loggers, scores)
            whole = self.live is None or frames is None or frames >= self.live.heldout_frames // self.live.sequences
            part = "" if whole else f"first {frames} frames, "
            self._say(
                trainer,
                scores.line(
                    f"at step {scores.step} (epoch {trainer.current_epoch}, "
                    f"{elapsed / 60:.1f} min; {part}evaluated in {self.last_eval_s:.0f} s)"
                ),
            )

    def _account(self, seconds: float, pairs: int) -> None:
        self.last_eval_s, self.measured = seconds, True
        if self.tally is not None:
            self.tally.tally.eval_s += seconds
        if self.live is not None:
            self.live.measured_eval(pairs, seconds)
            self.live.heldout_spent(seconds)


class BudgetStop(L.Callback):
    """Stops training at the first batch end after which another batch (as long as the last one)
    and ``reserve_s()`` (the final evaluation, re-estimated as the run measures the machine)
    would no longer fit before ``deadline`` (a ``clock()`` value): a slow or busy machine
    shortens training, not the budget."""

    def __init__(self, deadline: float, reserve_s: Callable[[], float], clock: Callable[[], float] = time.monotonic):
        self.deadline, self.reserve_s, self.clock = deadline, reserve_s, clock
        self.stopped_early = False
        self.stopped_at: float | None = None  # clock value
        self._last: float | None = None

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        now = self.clock()
        batch_s = now - self._last if self._last is not None else 0.0
        self._last = now
        if not trainer.should_stop and now + batch_s + self.reserve_s() >= self.deadline:
            trainer.should_stop = self.stopped_early = True
            self.stopped_at = now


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
