"""The LightningModule: Temporal Clip Training with the Collective Average Loss (Section III-E).

A training batch is B whole clips of T frame pairs (docs/INTERFACES.md). ``training_step`` walks
the clip's sub-clips of T_s pairs in order. The memory banks are a local variable: empty at the
clip's first frame, carried across sub-clips and detached between them (truncated BPTT); one
optimizer step per sub-clip on the Collective Average Loss (manual optimization). Nothing crosses
batches, so DDP and resume stay clean (Lightning docs, "Manual Optimization"). ``optim.sub_clips_per_step`` > 1
averages the CAL of that many consecutive sub-clips into one optimizer step (the T_s ablation
with the number of optimizer steps held equal, conf/experiment/ablation/ts1_th30_equal_steps.yaml).
With ``data.global_batch_size`` a batch holds several micro-batches (gradient accumulation,
:mod:`dvlo4d.data.batch_plan`): each optimizer step then averages their gradients, exactly the
step of one batch of all their clips, and under DDP all-reduces them once, at the step's last
backward.

Randomness of the model (dropout, random-K grouping) comes from the global torch RNG, which is
re-seeded at every training step from (seed, global step, rank): a resumed run draws exactly what
the uninterrupted run drew, whatever else touched the RNG in between.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import lightning as L
import numpy as np
import torch

from dvlo4d.config import Config, from_dict, is_composed, to_dict
from dvlo4d.data.batch_plan import BatchPlan
from dvlo4d.data.clip_batch import ClipBatch, PaddingBatch
from dvlo4d.errors import TrainingError
from dvlo4d.model.layers import synchronise_batchnorm
from dvlo4d.model.network import DVLO4D
from dvlo4d.model.predict import chunk_memory, predict_chunk, walk_pairs
from dvlo4d.training.callbacks import epoch_finished_in_batch_loop, normalize_epoch_end_checkpoint
from dvlo4d.training.losses import FrameLosses, PoseLoss, collective_average_loss, frame_loss, loss_log_row
from dvlo4d.training.optimizer_step import NonfiniteGuard, adam, backward_sync, gradient_norm, step_seed
from dvlo4d.training.ranks import broadcast_from_rank0
from dvlo4d.training.schedule import batch_plan, lr_scale, step_decay
from dvlo4d.training.sub_clips import SubClip, sub_clip_groups
from dvlo4d.training.validation import SequenceValidation
from dvlo4d.training.validation_report import batches_done

log = logging.getLogger(__name__)


class DVLO4DModule(L.LightningModule):
    """DVLO4D + Collective Average Loss. ``config`` is the full resolved config (dict or Config)."""

    def __init__(self, config: dict[str, Any] | Config):
        super().__init__()
        # the composed config as it is; a plain dict (a stored run's) is validated by the schema first
        cfg = config if is_composed(config) else from_dict(config if isinstance(config, dict) else to_dict(config))
        # plain containers only: OmegaConf objects break torch>=2.6 weights_only loading
        self.save_hyperparameters({"config": to_dict(cfg)})
        if cfg.optim.sub_clips_per_step < 1:
            raise ValueError(f"optim.sub_clips_per_step: must be >= 1, got {cfg.optim.sub_clips_per_step}")
        self.cfg = cfg
        self.net = DVLO4D(cfg.model)
        self.pose_loss = PoseLoss(cfg.loss.k_t_init, cfg.loss.k_q_init)
        self.automatic_optimization = False
        self.nonfinite = NonfiniteGuard(cfg.trainer.max_nonfinite_steps)
        self.batch_plan: BatchPlan | None = None  # set in setup(), when the world size is known
        self.lr_scale = 1.0
        self.validation = SequenceValidation()

    @property
    def nonfinite_steps(self) -> int:
        """Optimizer steps skipped for a non-finite loss or gradient in this run."""
        return self.nonfinite.count

    def setup(self, stage: str) -> None:
        """The run's batch plan (the datamodule's, :func:`~dvlo4d.training.schedule.batch_plan`) and the lr it implies
        (``optim.lr_scaling``, once, here: :mod:`dvlo4d.training.schedule`). With
        ``trainer.sync_batchnorm`` on several ranks every BatchNorm all-reduces its (masked) sums
        (:func:`~dvlo4d.model.layers.synchronise_batchnorm`; Lightning's own would swap in
        ``torch.nn.SyncBatchNorm``, GPU-only and without the validity mask)."""
        world = self.trainer.world_size if self._trainer is not None else 1
        self.batch_plan = batch_plan(self._trainer, self.cfg.data)  # the datamodule's
        o = self.cfg.optim
        self.lr_scale = lr_scale(o.lr_scaling, self.batch_plan.global_batch, int(o.base_batch_size))
        if self.cfg.trainer.sync_batchnorm and world > 1:
            synchronise_batchnorm(self.net)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return adam(self.named_parameters(), self.cfg.optim, self.cfg.optim.lr * self.lr_scale)

    def lr_factor(self, epoch: int) -> float:
        """The lr's decay at ``epoch`` (:func:`~dvlo4d.training.schedule.step_decay`)."""
        return step_decay(self.cfg.optim, epoch)

    def on_train_epoch_start(self) -> None:
        for group in self.optimizers().optimizer.param_groups:
            group["lr"] = group["initial_lr"] * self.lr_factor(self.current_epoch)

    # ------------------------------------------------------------------ the training step

    def walk_pairs(self, batch: ClipBatch, start: int, stop: int, memory: Any) -> tuple[list[Any], Any]:
        """Network outputs of pairs ``start..stop-1`` (:func:`dvlo4d.model.predict.walk_pairs`).
        During the memory warm-up (``optim.memory_warmup_epochs``) every training pair sees empty
        banks: the pose must come from the pair itself before the TIU may lean on the pose
        history (a short-run shortcut otherwise)."""
        warmup = self.training and self.current_epoch < self.cfg.optim.memory_warmup_epochs
        return walk_pairs(self.net, batch, start, stop, memory, hide_memory=warmup)

    def run_sub_clip(self, batch: ClipBatch, start: int, stop: int, memory: Any):
        """Forward pairs ``start..stop-1``; returns (the CAL of Eq. 10, per-frame losses, memory)."""
        outs, memory = self.walk_pairs(batch, start, stop, memory)
        frames = [self.pair_losses(out, batch.rel_poses[:, i]) for i, out in zip(range(start, stop), outs)]
        return collective_average_loss(frames), frames, memory

    def pair_losses(self, out: Any, rel_pose: torch.Tensor) -> FrameLosses:
        """The losses of one pair's output against its target (B, 4, 4): the summand of Eq. 10."""
        refined = (out.q_re, out.t_re) if self.cfg.model.use_tiu else (None, None)
        c = self.cfg.loss
        return frame_loss(self.pose_loss, rel_pose, out.q, out.t, *refined, list(c.alpha), c.beta)

    def training_step(self, batch: ClipBatch, batch_idx: int) -> None:
        """One batch = the clips of one optimizer step of this rank: ``accumulation`` micro-batches
        (:meth:`~dvlo4d.data.clip_batch.ClipBatch.micro_batches`). Each sub-clip group
        (:func:`~dvlo4d.training.sub_clips.sub_clip_groups`) is one optimizer step on the mean
        CAL over its sub-clips and the micro-batches, i.e. the step of one batch of all those
        clips (every loss is a batch mean); each micro-batch carries its own memory, empty at the
        clip's first frame."""
        torch.manual_seed(step_seed(self.cfg.run.seed, self.global_step, self.global_rank))
        t0 = time.perf_counter()
        B, T = batch.clips, batch.pairs
        parts = batch.micro_batches(self.batch_plan.accumulation if self.batch_plan else 1)
        memories = [chunk_memory(self.net, None, True, p.clips, self.device) for p in parts]  # a clip's start
        logs: list[dict[str, float]] = []
        for group in sub_clip_groups(T, batch.sub_clip_len, self.cfg.optim.sub_clips_per_step):
            logs += self._optimizer_step(group, parts, memories, batch.keys)
        self._log_training(logs, B, B * T / (time.perf_counter() - t0), float(batch.read.corrupt_total))

    def _optimizer_step(
        self, group: list[SubClip], parts: list[ClipBatch], memories: list[Any], keys: list[str]
    ) -> list[dict[str, float]]:
        """One optimizer step on the mean CAL of a sub-clip group over the micro-batches (their
        memories carried on in place, detached: truncated BPTT); skipped, and counted, when a loss
        or the gradient is not finite. Returns the group's log rows (none when skipped)."""
        opt = self.optimizers()
        opt.zero_grad(set_to_none=True)
        backwards = len(group) * len(parts)  # only the step's last backward all-reduces (DDP)
        weight = 1.0 / backwards
        done: list[tuple[torch.Tensor, list[FrameLosses]]] = []
        finite = True
        for sub in group:
            for a, part in enumerate(parts):
                loss, frames, memory = self.run_sub_clip(part, sub.start, sub.stop, memories[a])
                memories[a] = memory.detach()  # no gradient into the previous sub-clip
                done.append((loss, frames))
                # collective: under DDP a rank that skipped its backward alone would hang the others
                if not self.trainer.strategy.reduce_boolean_decision(bool(torch.isfinite(loss)), all=True):
                    self.nonfinite.skip("loss", part.keys)
                    finite = False
                elif finite:
                    with backward_sync(self.trainer.strategy, last=len(done) == backwards):
                        self.manual_backward(loss * weight if weight != 1.0 else loss)
        scaler = getattr(self.trainer.precision_plugin, "scaler", None)
        grad_norm = gradient_norm(self.parameters(), scaler, self.device) if finite else None
        if grad_norm is not None and not torch.isfinite(grad_norm) and scaler is None:
            self.nonfinite.skip("gradient", keys)  # all-reduced gradients: the same on every rank
            finite = False
        if not finite:
            opt.zero_grad(set_to_none=True)
            return []
        if self.cfg.optim.grad_clip_norm > 0:
            self.clip_gradients(opt, gradient_clip_val=self.cfg.optim.grad_clip_norm, gradient_clip_algorithm="norm")
        opt.step()
        return [loss_log_row(loss, frames, grad_norm, self.pose_loss) for loss, frames in done]

    def _log_training(self, logs: list[dict[str, float]], B: int, pairs_per_s: float, corrupt: float) -> None:
        """The batch's means and rates. One step count everywhere: every point is keyed by the
        optimizer step (``global_step``, as the checkpoints, the console, the held-out points and
        the trajectory images): Lightning keys ``self.log`` from ``training_step`` by its batch
        counter unless a metric named ``step`` is logged, and under manual optimization one
        batch makes several optimizer steps. The batch count is logged beside it."""
        if logs:
            mean = {f"train/{k}": float(np.mean([d[k] for d in logs])) for k in logs[0]}
            self.log_dict(mean, on_step=True, on_epoch=True, batch_size=B, sync_dist=True)
        step_values = {
            "step": float(self.global_step),
            "train/batch": float(batches_done(self._trainer)),
            "train/lr": self.optimizers().param_groups[0]["lr"],
            "train/pairs_per_s": pairs_per_s,
            "train/nonfinite_steps": float(self.nonfinite_steps),
        }
        self.log_dict(step_values, on_step=True, on_epoch=False, batch_size=B)
        # distinct corrupt clips this rank met so far in this start (ClipDataModule): the epoch's
        # last value, the largest over the ranks
        self.log(
            "data/corrupt_samples", corrupt, on_step=False, on_epoch=True, reduce_fx="max", sync_dist=True, batch_size=B
        )

    def on_train_epoch_end(self) -> None:
        """The epoch means (``train/..._epoch``) at the optimizer step the epoch ended on."""
        self.log("step", float(self.global_step), on_step=False, on_epoch=True, reduce_fx="max")

    def on_train_end(self) -> None:
        """A run that ends without one optimizer step has trained nothing: an error, not a
        result (unless it was stopped on purpose, by a signal or the time budget)."""
        if self.trainer.global_step == 0 and not self.trainer.should_stop:
            raise TrainingError(
                f"training ended without a single optimizer step ({self.nonfinite_steps} "
                f"non-finite step(s) skipped): are the training targets valid (labeled "
                f"sequences, finite poses)? The checkpoint written holds untrained weights"
            )

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Never write a poisoned checkpoint."""
        bad = [n for n, p in self.named_parameters() if not torch.isfinite(p).all()]
        if bad:
            raise FloatingPointError(f"refusing to checkpoint non-finite parameters: {bad[:5]}")
        checkpoint["dvlo4d_nonfinite_steps"] = self.nonfinite_steps
        if self._trainer is not None and self.trainer.training:
            checkpoint["dvlo4d_epoch_finished"] = epoch_finished_in_batch_loop(self.trainer)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.nonfinite.count = int(checkpoint.get("dvlo4d_nonfinite_steps", 0))
        normalize_epoch_end_checkpoint(checkpoint)  # before Lightning restores its loops

    # ------------------------------------------------------------------ validation

    @torch.no_grad()
    def predict_chunk(self, batch: ClipBatch, memory: Any) -> tuple[torch.Tensor, Any]:
        """Relative poses (B, T, 4, 4) of every pair of a chunk, the memory carried through."""
        return predict_chunk(self.net, batch, memory)

    def on_validation_epoch_start(self) -> None:
        """Every rank validates rank 0's network, the one the checkpoint holds: DDP broadcasts the
        BatchNorm statistics at the start of each training forward, so after the last step every
        rank holds its own running statistics (a sequence's score then depended on its rank)."""
        broadcast_from_rank0(self.net.buffers())
        self.validation.start()

    def validation_step(self, batch: ClipBatch | PaddingBatch, batch_idx: int) -> None:
        self.validation.score(self.net, batch, self.predict_chunk)

    def on_validation_epoch_end(self) -> None:
        """The validation's figures (``val/...``), keyed by the optimizer step; the console line
        and the trajectory images are :class:`~dvlo4d.training.validation_report.ValidationReport`'s."""
        results = self.validation.finish(self.global_step, self.device)
        self.log_dict({f"val/{k}": float(v) for k, v in results.items()}, sync_dist=False, rank_zero_only=False)
        self.log("step", float(self.global_step), sync_dist=False, rank_zero_only=False)
