"""What a fit will do, in numbers: the global batch, optimizer steps, clips, learning rate.

The paper's schedule (Section IV-B) is 300 epochs of batch 8 with the lr decayed every 13
epochs. Under DDP an epoch's length depends on the world size, so :func:`training_schedule`
works it out from the config, the world size and the training clip count, and
:class:`ScheduleReport` says it at the start of every fit (console, ``<run>/schedule.yaml`` and
the loggers' hyper-parameters), with a warning when many clips sit out every epoch.

Learning-rate scaling (``optim.lr_scaling``) follows mmengine's ``auto_scale_lr`` (linear in the
global batch over ``optim.base_batch_size``; Goyal et al. 2017) or its square root (Krizhevsky
2014, common with Adam); ``none`` keeps ``optim.lr`` at any batch.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import lightning as L
from omegaconf import OmegaConf

from dvlo4d.data.batch_plan import BatchPlan, batch_plan_of
from dvlo4d.errors import ConfigError

log = logging.getLogger(__name__)

LR_SCALINGS = ("none", "linear", "sqrt")
SIT_OUT_WARN_FRACTION = 0.10  # warn when more of the training clips sit out every epoch


def lr_scale(rule: str, global_batch: int, base_batch: int) -> float:
    """The factor ``optim.lr_scaling`` applies to ``optim.lr`` (and ``optim.min_lr``)."""
    if rule not in LR_SCALINGS:
        raise ConfigError(f"optim.lr_scaling={rule!r} must be one of {', '.join(LR_SCALINGS)}")
    ratio = global_batch / base_batch
    return {"none": 1.0, "linear": ratio, "sqrt": math.sqrt(ratio)}[rule]


def step_decay(optim: Any, epoch: int) -> float:
    """The factor on the initial lr at ``epoch``: "exponential decay every 13 epochs until it
    reached 0.00001" (Section IV-B), i.e. StepLR(``optim.decay_every_epochs``,
    ``optim.decay_factor``) floored at ``optim.min_lr``, as EfficientLO-Net's train.py. A pure
    function of the epoch (no scheduler state), so a resumed run gets the same lr wherever it
    stopped. The floor is a fraction of the initial lr, so ``optim.lr_scaling`` scales both."""
    return max(optim.decay_factor ** (epoch // optim.decay_every_epochs), optim.min_lr / optim.lr)


def steps_per_batch(clip_len: int, sub_clip_len: int, sub_clips_per_step: int) -> int:
    """Optimizer steps of one training batch: one per ``sub_clips_per_step`` sub-clips of T_s
    (Section III-E: one Collective Average Loss step per sub-clip)."""
    sub_clips = math.ceil(clip_len / sub_clip_len)
    return math.ceil(sub_clips / sub_clips_per_step)


@dataclass(frozen=True)
class TrainingSchedule:
    """The numbers of one fit (see :func:`training_schedule`)."""

    world_size: int
    per_rank_batch: int
    accumulation: int
    global_batch: int
    train_clips: int
    batches_per_epoch: int
    clips_sitting_out: int
    optimizer_steps_per_batch: int
    optimizer_steps_per_epoch: int
    epochs: int
    total_optimizer_steps: int
    lr_scaling: str
    lr: float
    min_lr: float
    decay_every_epochs: int
    decay_factor: float
    min_lr_from_epoch: int

    @property
    def sit_out_fraction(self) -> float:
        return self.clips_sitting_out / self.train_clips if self.train_clips else 0.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def lines(self) -> list[str]:
        """The start block, one fact a line."""
        s = self
        return [
            f"world size {s.world_size}: {s.per_rank_batch} clip(s) per rank x {s.accumulation} accumulation "
            f"step(s) x {s.world_size} rank(s) = global batch {s.global_batch}",
            f"{s.train_clips} training clips: {s.batches_per_epoch} global batch(es) per epoch, "
            f"{s.clips_sitting_out} clip(s) ({100 * s.sit_out_fraction:.0f} %) sit out every epoch",
            f"{s.optimizer_steps_per_batch} optimizer step(s) per batch (one per sub-clip group): "
            f"{s.optimizer_steps_per_epoch} per epoch, {s.total_optimizer_steps} in {s.epochs} epochs",
            f"lr {s.lr:.3g} (optim.lr_scaling={s.lr_scaling}), x{s.decay_factor:g} every {s.decay_every_epochs} "
            f"epoch(s), floor {s.min_lr:.3g} from epoch {s.min_lr_from_epoch}",
        ]


def min_lr_epoch(lr: float, min_lr: float, decay_every: int, factor: float) -> int:
    """The first epoch whose step-decayed lr is at the floor ``min_lr`` (-1: never)."""
    if min_lr >= lr:
        return 0
    if min_lr <= 0 or factor >= 1:
        return -1
    decays = math.ceil(math.log(min_lr / lr) / math.log(factor) - 1e-9)
    return decays * decay_every


def batch_plan(trainer: L.Trainer | None, data: Any) -> BatchPlan:
    """The run's batch plan: the one the datamodule computed in its set-up (it runs first), else
    (a module fitted on plain loaders, or no trainer) the plan of ``data`` on the trainer's world."""
    plan = getattr(trainer.datamodule, "batch_plan", None) if trainer is not None else None
    return plan if isinstance(plan, BatchPlan) else batch_plan_of(data, trainer.world_size if trainer else 1)


def training_schedule(
    cfg: Any, plan: BatchPlan, train_clips: int, batches_per_epoch: int | None = None
) -> TrainingSchedule:
    """The schedule of ``cfg`` (the composed config) under the batch ``plan`` with ``train_clips``
    training clips; ``batches_per_epoch`` overrides the count (``trainer.limit_train_batches``)."""
    o = cfg.optim
    full = train_clips // plan.global_batch
    batches = full if batches_per_epoch is None else min(full, int(batches_per_epoch))
    per_batch = steps_per_batch(int(cfg.data.clip_len), int(cfg.data.sub_clip_len), int(o.sub_clips_per_step))
    scale = lr_scale(str(o.lr_scaling), plan.global_batch, int(o.base_batch_size))
    lr, min_lr = float(o.lr) * scale, float(o.min_lr) * scale
    epochs = int(cfg.trainer.max_epochs)
    return TrainingSchedule(
        world_size=plan.world_size,
        per_rank_batch=plan.per_rank,
        accumulation=plan.accumulation,
        global_batch=plan.global_batch,
        train_clips=train_clips,
        batches_per_epoch=batches,
        clips_sitting_out=train_clips - full * plan.global_batch,
        optimizer_steps_per_batch=per_batch,
        optimizer_steps_per_epoch=batches * per_batch,
        epochs=epochs,
        total_optimizer_steps=batches * per_batch * epochs,
        lr_scaling=str(o.lr_scaling),
        lr=lr,
        min_lr=min_lr,
        decay_every_epochs=int(o.decay_every_epochs),
        decay_factor=float(o.decay_factor),
        min_lr_from_epoch=min_lr_epoch(lr, min_lr, int(o.decay_every_epochs), float(o.decay_factor)),
    )


def sit_out_warning(s: TrainingSchedule) -> str | None:
    """The warning for a run where more than 10 % of the training clips sit out every epoch."""
    if s.sit_out_fraction <= SIT_OUT_WARN_FRACTION:
        return None
    return (
        f"{s.clips_sitting_out} of {s.train_clips} training clips ({100 * s.sit_out_fraction:.0f} %) sit out "
        f"every epoch: the global batch {s.global_batch} does not divide the clip count. Use a smaller "
        f"data.global_batch_size, or more clips: overlapping training clips (dvlo4d shards --clip-stride, "
        f"docs/TRAINING.md)"
    )


class ScheduleReport(L.Callback):
    """At the start of a fit, on global rank 0: the start block on the console and in
    ``<run_dir>/schedule.yaml``, and the schedule in every logger's hyper-parameters."""

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.schedule: TrainingSchedule | None = None

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        # after the datamodule's setup (clips known), before Lightning logs the hyper-parameters
        # (TensorBoard's hparams.yaml is written once, then)
        clips = int(getattr(trainer.datamodule, "train_clip_count", 0) or 0)
        if stage != "fit" or not clips:
            return
        plan = batch_plan(trainer, pl_module.cfg.data)
        s = training_schedule(pl_module.cfg, plan, clips)
        limit = trainer.limit_train_batches
        if isinstance(limit, int) or (isinstance(limit, float) and limit < 1.0):
            limited = limit if isinstance(limit, int) else int(s.batches_per_epoch * limit)
            s = training_schedule(pl_module.cfg, plan, clips, limited)
        self.schedule = s
        if not trainer.is_global_zero:
            return
        print("[dvlo4d] schedule: " + "\n[dvlo4d] schedule: ".join(s.lines()), flush=True)
        warning = sit_out_warning(s)
        if warning:
            log.warning(warning)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "schedule.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(s.as_dict())))
        for logger in trainer.loggers:
            logger.log_hyperparams({"schedule": s.as_dict()})
