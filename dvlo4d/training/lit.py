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
import math
import time
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import lightning as L
import numpy as np
import torch
from omegaconf import DictConfig

from dvlo4d.config import from_dict, is_composed, to_dict
from dvlo4d.data.batch_plan import BatchPlan, micro_batches, plan_batches
from dvlo4d.errors import TrainingError
from dvlo4d.model.layers import synchronise_batchnorm
from dvlo4d.model.network import DVLO4D
from dvlo4d.model.predict import predicted_pose, walk_pairs
from dvlo4d.training.callbacks import epoch_finished_in_batch_loop, normalize_epoch_end_checkpoint
from dvlo4d.training.losses import FrameLosses, PoseLoss, collective_average_loss, frame_loss
from dvlo4d.training.schedule import lr_scale

log = logging.getLogger(__name__)


def step_seed(seed: int, step: int, rank: int) -> int:
    """A 63-bit seed, a pure function of (seed, step, rank)."""
    return int(np.random.SeedSequence([seed, step, rank]).generate_state(2, np.uint64)[0] >> np.uint64(1))


class DVLO4DModule(L.LightningModule):
    """DVLO4D + Collective Average Loss. ``config`` is the full resolved config (dict or DictConfig)."""

    def __init__(self, config: dict[str, Any] | DictConfig):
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
        self.nonfinite_steps = 0
        self.batch_plan: BatchPlan | None = None  # set in setup(), when the world size is known
        self.lr_scale = 1.0
        self._val_memory = None
        self._val_skipped: list[str] = []  # chunks of this validation that could not be read (all ranks' after the end)
        self._val_metric = None  # created lazily on the module's device

    # ------------------------------------------------------------------ optimisation

    def setup(self, stage: str) -> None:
        """The batch plan on this world (``data.global_batch_size``) and the lr it implies
        (``optim.lr_scaling``, once, here: :mod:`dvlo4d.training.schedule`)."""
        world = self.trainer.world_size if self._trainer is not None else 1
        self.batch_plan = plan_batches(int(self.cfg.data.batch_size), self.cfg.data.global_batch_size, world)
        self.lr_scale = lr_scale(
            self.cfg.optim.lr_scaling, self.batch_plan.global_batch, int(self.cfg.optim.base_batch_size)
        )
        if self.cfg.trainer.sync_batchnorm and world > 1:
            self._sync_batchnorm()
        if self.lr_scale != 1.0:
            log.info(
                "optim.lr_scaling=%s: lr %.3g x %.3g = %.3g for the global batch %d (base %d)",
                self.cfg.optim.lr_scaling,
                self.cfg.optim.lr,
                self.lr_scale,
                self.cfg.optim.lr * self.lr_scale,
                self.batch_plan.global_batch,
                self.cfg.optim.base_batch_size,
            )

    def _sync_batchnorm(self) -> None:
        """``trainer.sync_batchnorm``: BatchNorm statistics over the global batch, every BatchNorm
        of the network all-reducing its (masked) sums (:func:`~dvlo4d.model.layers.synchronise_batchnorm`).
        Lightning's own ``sync_batchnorm`` is not used: ``torch.nn.SyncBatchNorm`` runs on GPUs
        only and would drop the channel-last BatchNorms' reshape and validity mask."""
        synchronise_batchnorm(self.net)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        o = self.cfg.optim
        lr = o.lr * self.lr_scale
        offsets = [p for n, p in self.named_parameters() if "sampling_offsets" in n]
        offset_ids = {id(p) for p in offsets}
        rest = [p for p in self.parameters() if id(p) not in offset_ids]
        groups = [{"params": rest, "lr": lr, "initial_lr": lr}]
        if offsets:  # Deformable DETR (fundamentalvision/Deformable-DETR, main.py lr_linear_proj_mult) trains its offset projections at 0.1x the lr
            groups.append({"params": offsets, "lr": lr * o.offset_lr_mult, "initial_lr": lr * o.offset_lr_mult})
        return torch.optim.Adam(groups, lr=lr, betas=tuple(o.betas), eps=o.eps, weight_decay=o.weight_decay)

    def lr_factor(self, epoch: int) -> float:
        """ "Exponential decay every 13 epochs until it reached 0.00001" (Section IV-B): StepLR(13,
        0.7) with the lr floored at 1e-5, as EfficientLO-Net's train.py. A pure function of the
        epoch (no scheduler state), so a resumed run gets the same lr wherever it stopped. The
        floor is a fraction of the initial lr, so ``optim.lr_scaling`` scales both."""
        o = self.cfg.optim
        return max(o.decay_factor ** (epoch // o.decay_every_epochs), o.min_lr / o.lr)

    def on_train_epoch_start(self) -> None:
        for group in self.optimizers().optimizer.param_groups:
            group["lr"] = group["initial_lr"] * self.lr_factor(self.current_epoch)

    # ------------------------------------------------------------------ clip walking

    def _frame_losses(self, out: Any, rel_pose: torch.Tensor) -> FrameLosses:
        use_re = self.cfg.model.use_tiu
        return frame_loss(
            self.pose_loss,
            rel_pose,
            out.q,
            out.t,
            out.q_re if use_re else None,
            out.t_re if use_re else None,
            list(self.cfg.loss.alpha),
            self.cfg.loss.beta,
        )

    def memory_warmup(self) -> bool:
        """True while ``optim.memory_warmup_epochs`` hides the memory from training pairs."""
        return self.training and self.current_epoch < self.cfg.optim.memory_warmup_epochs

    def walk_pairs(self, batch: dict[str, Any], start: int, stop: int, memory: Any) -> tuple[list[Any], Any]:
        """Network outputs of pairs ``start..stop-1`` (:func:`dvlo4d.model.predict.walk_pairs`).
        During the memory warm-up every pair sees empty banks: the pose must come from the pair
        itself before the TIU may lean on the pose history (a short-run shortcut otherwise)."""
        return walk_pairs(self.net, batch, start, stop, memory, hide_memory=self.memory_warmup())

    def run_sub_clip(self, batch: dict[str, Any], start: int, stop: int, memory: Any):
        """Forward pairs ``start..stop-1``; returns (CAL loss, per-frame losses, memory)."""
        outs, memory = self.walk_pairs(batch, start, stop, memory)
        frames = [self._frame_losses(out, batch["rel_poses"][:, i]) for i, out in zip(range(start, stop), outs)]
        return collective_average_loss(frames), frames, memory

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """One batch = the clips of one optimizer step of this rank: ``accumulation`` micro-batches
        (:func:`dvlo4d.data.batch_plan.micro_batches`). Each sub-clip group is one optimizer step
        on the mean CAL over its sub-clips and the micro-batches, i.e. the step of one batch of
        all those clips (every loss is a batch mean); each micro-batch carries its own memory."""
        torch.manual_seed(step_seed(self.cfg.run.seed, self.global_step, self.global_rank))
        opt = self.optimizers()
        t0 = time.perf_counter()
        rel = batch["rel_poses"]
        B, T = rel.shape[:2]
        T_s = int(batch.get("sub_clip_len", self.cfg.data.sub_clip_len))
        parts = micro_batches(batch, self.batch_plan.accumulation if self.batch_plan else 1)
        # reset: every clip starts at its first frame
        memories = [self.net.init_memory(p["rel_poses"].shape[0], rel.device) for p in parts]
        logs: list[dict[str, float]] = []
        starts = list(range(0, T, T_s))
        per_step = self.cfg.optim.sub_clips_per_step  # sub-clips whose mean CAL makes one optimizer step
        for first in range(0, len(starts), per_step):
            group = starts[first : first + per_step]
            weight = 1.0 / (len(group) * len(parts))
            opt.zero_grad(set_to_none=True)
            done: list[tuple[torch.Tensor, list[FrameLosses]]] = []
            group_ok = True
            backwards = len(group) * len(parts)  # only the last one of the step all-reduces (DDP)
            for start in group:
                for a, part in enumerate(parts):
                    loss, frames, memory = self.run_sub_clip(part, start, min(start + T_s, T), memories[a])
                    memories[a] = memory.detach()  # truncated BPTT: no gradient into the previous sub-clip
                    done.append((loss, frames))
                    # collective: under DDP a rank that skipped its backward alone would hang the others
                    if not self.trainer.strategy.reduce_boolean_decision(bool(torch.isfinite(loss)), all=True):
                        self._skip_nonfinite("loss", part)
                        group_ok = False
                    elif group_ok:
                        with self._backward_sync(last=len(done) == backwards):
                            self.manual_backward(loss * weight if weight != 1.0 else loss)
            if not group_ok:
                opt.zero_grad(set_to_none=True)
                continue
            grad_norm = self._grad_norm()  # all-reduced gradients: the same decision on every rank
            if not torch.isfinite(grad_norm) and not self._has_grad_scaler():
                opt.zero_grad(set_to_none=True)
                self._skip_nonfinite("gradient", batch)
                continue
            if self.cfg.optim.grad_clip_norm > 0:
                self.clip_gradients(
                    opt, gradient_clip_val=self.cfg.optim.grad_clip_norm, gradient_clip_algorithm="norm"
                )
            opt.step()
            logs.extend(self._sub_clip_log(loss, frames, grad_norm) for loss, frames in done)
        if logs:
            mean = {k: float(np.mean([d[k] for d in logs])) for k in logs[0]}
            self.log_dict(
                {f"train/{k}": v for k, v in mean.items()}, on_step=True, on_epoch=True, batch_size=B, sync_dist=True
            )
        self._log_step_axis(B)
        self.log("train/lr", opt.param_groups[0]["lr"], on_step=True, on_epoch=False, batch_size=B)
        self.log("train/pairs_per_s", B * T / (time.perf_counter() - t0), on_step=True, on_epoch=False, batch_size=B)
        self.log("train/nonfinite_steps", float(self.nonfinite_steps), on_step=True, on_epoch=False, batch_size=B)
        # distinct corrupt clips this rank met so far in this start (ClipDataModule): the epoch's
        # last value, the largest over the ranks
        self.log(
            "data/corrupt_samples",
            float(batch.get("corrupt_total", 0)),
            on_step=False,
            on_epoch=True,
            reduce_fx="max",
            sync_dist=True,
            batch_size=B,
        )

    def _batch_count(self) -> int:
        """Training batches done in this run so far, the one ending now included."""
        loop = self._trainer.fit_loop.epoch_loop if self._trainer is not None else None
        return int(getattr(loop, "_batches_that_stepped", 0)) + 1 if loop is not None else 0

    def _log_step_axis(self, batch_size: int) -> None:
        """One step count everywhere: every logged point is keyed by the optimizer step
        (``global_step``, as the checkpoints, the console, the held-out points and the trajectory
        images). Lightning keys ``self.log`` from ``training_step`` by its batch counter unless a
        metric named ``step`` is logged; under manual optimization one batch makes several
        optimizer steps (one per sub-clip group), so both axes differ. The batch count is
        logged beside it (``train/batch``)."""
        self.log("step", float(self.global_step), on_step=True, on_epoch=False, batch_size=batch_size)
        self.log("train/batch", float(self._batch_count()), on_step=True, on_epoch=False, batch_size=batch_size)

    def on_train_epoch_end(self) -> None:
        """The epoch means (``train/..._epoch``) at the optimizer step the epoch ended on."""
        self.log("step", float(self.global_step), on_step=False, on_epoch=True, reduce_fx="max")

    def _sub_clip_log(self, loss: torch.Tensor, frames: list[FrameLosses], grad_norm: torch.Tensor) -> dict[str, float]:
        out = {
            "loss": loss.item(),
            "grad_norm": grad_norm.item(),
            "k_t": self.pose_loss.k_t.item(),
            "k_q": self.pose_loss.k_q.item(),
        }
        levels = len(frames[0].levels)
        for j in range(levels):  # level names l3 (coarsest) .. l0 (finest), as in the paper
            out[f"loss_l{levels - 1 - j}"] = float(np.mean([f.levels[j].item() for f in frames]))
        if frames[0].refined is not None:
            out["loss_refined"] = float(np.mean([f.refined.item() for f in frames]))
        return out

    def _backward_sync(self, last: bool) -> AbstractContextManager[Any]:
        """Gradient all-reduce only at the last backward of an optimizer step: the ones before
        it (accumulated micro-batches, ``optim.sub_clips_per_step`` sub-clips) run under DDP's
        ``no_sync`` (Lightning's ``block_backward_sync``) and sum into the local ``.grad``, which
        the last one reduces as a whole: one all-reduce per step instead of one per backward
        (Lightning docs, "Efficient Gradient Accumulation"). A no-op off DDP."""
        block = getattr(self.trainer.strategy, "block_backward_sync", None) if self._trainer else None
        return nullcontext() if last or block is None else block()

    def _grad_norm(self) -> torch.Tensor:
        grads = [p.grad.detach().norm() for p in self.parameters() if p.grad is not None]
        norm = torch.stack(grads).norm() if grads else torch.zeros((), device=self.device)
        scaler = getattr(self.trainer.precision_plugin, "scaler", None) if self._trainer else None
        return norm / scaler.get_scale() if scaler is not None else norm

    def _has_grad_scaler(self) -> bool:
        return self._trainer is not None and getattr(self.trainer.precision_plugin, "scaler", None) is not None

    def _skip_nonfinite(self, what: str, batch: dict[str, Any]) -> None:
        """NaN/Inf guard: the step is skipped (weights untouched), counted, and after
        ``trainer.max_nonfinite_steps`` such steps training stops with an error."""
        self.nonfinite_steps += 1
        log.warning(
            "non-finite %s in a sub-clip of clips %s: step skipped (%d so far)",
            what,
            list(batch.get("keys", [])),
            self.nonfinite_steps,
        )
        limit = self.cfg.trainer.max_nonfinite_steps
        if limit and self.nonfinite_steps >= limit:
            raise FloatingPointError(
                f"{self.nonfinite_steps} non-finite training steps (limit "
                f"trainer.max_nonfinite_steps={limit}); last clips {list(batch.get('keys', []))}"
            )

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
        self.nonfinite_steps = int(checkpoint.get("dvlo4d_nonfinite_steps", 0))
        normalize_epoch_end_checkpoint(checkpoint)  # before Lightning restores its loops

    # ------------------------------------------------------------------ validation

    @property
    def val_metric(self):
        """Devkit t_rel/r_rel per validation sequence, scored in the LiDAR frame (the camera-0
        numbers of ``dvlo4d evaluate`` differ by ~5e-4 points: Tr's lever arm)."""
        from dvlo4d.evaluation.metrics_torch import OdometryMetric

        if self._val_metric is None:
            self._val_metric = OdometryMetric().to(self.device)
        return self._val_metric

    @torch.no_grad()
    def predict_chunk(self, batch: dict[str, Any], memory: Any) -> tuple[torch.Tensor, Any]:
        """Relative poses (B, T, 4, 4) of every pair of a chunk, the memory carried through."""
        outs, memory = self.walk_pairs(batch, 0, batch["rel_poses"].shape[1], memory)
        return torch.stack([predicted_pose(out) for out in outs], dim=1), memory

    def on_validation_epoch_start(self) -> None:
        """Every rank validates rank 0's network, the one the checkpoint holds: DDP broadcasts the
        BatchNorm statistics at the start of each training forward, so after the last step every
        rank holds its own running statistics (a sequence's score then depended on its rank)."""
        if self.trainer.world_size > 1 and torch.distributed.is_available() and torch.distributed.is_initialized():
            for buffer in self.net.buffers():
                torch.distributed.broadcast(buffer.data, src=0)

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._val_skipped += list(batch.get("corrupt_keys", []))
        if batch.get("padding", False):
            return  # a rank without a validation sequence: nothing to score (see ClipDataModule)
        B = batch["rel_poses"].shape[0]
        if batch.get("is_first_chunk", True) or self._val_memory is None:
            self._val_memory = self.net.init_memory(B, self.device)
        pred, self._val_memory = self.predict_chunk(batch, self._val_memory)
        frames = batch["frame_index"][:, 1:]  # pair i ends at frame i+1
        for b in range(B):
            self.val_metric.update([batch["sequence"][b]] * pred.shape[1], frames[b], pred[b], batch["rel_poses"][b])

    def on_validation_epoch_end(self) -> None:
        metric = self.val_metric
        results = metric.compute()
        skipped = self._skipped_chunks()
        results["sequences_scored"] = torch.tensor(float(sum(k.startswith("t_rel/") for k in results)))
        results["chunks_skipped"] = torch.tensor(float(skipped))
        if skipped:
            # scored on part of the set: a figure no other validation can be compared with, so
            # it never ranks (top-k, early stopping) above one that read everything
            log.warning(
                "validation at step %d: %d chunk(s) could not be read (%s); val/%s is logged as inf",
                self.global_step,
                skipped,
                ", ".join(self._val_skipped[:5]) or "on another rank",
                "t_rel_mean",
            )
            results["t_rel_mean"] = torch.tensor(float("inf"))
        self.log_dict({f"val/{k}": float(v) for k, v in results.items()}, sync_dist=False, rank_zero_only=False)
        # keyed by the optimizer step, as the trajectory images below (see _log_step_axis)
        self.log("step", float(self.global_step), sync_dist=False, rank_zero_only=False)
        if self.global_rank == 0 and not self.trainer.sanity_checking:
            self._log_trajectories(metric)
            self._say_validation(results)
        metric.reset()
        self._val_memory = None
        self._val_skipped = []

    def _skipped_chunks(self) -> int:
        """Chunks of this validation skipped on any rank (summed over the ranks)."""
        count = torch.tensor(float(len(self._val_skipped)), device=self.device)
        if self.trainer.world_size > 1 and torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(count)
        return int(count.item())

    def _say_validation(self, results: dict[str, torch.Tensor]) -> None:
        """One console line per validation: the mean t_rel and each sequence's (the bar keeps the loss)
        and the mean per-pair RPE, at the optimizer step (the step of every logged point) with the
        batch count beside it. Sequences shorter than KITTI's shortest segment (100 m) have no
        t_rel: the line says so, and the RPE is then the figure to follow."""
        per_seq = ", ".join(
            f"{k.split('/', 1)[1]}: {float(v):.1f}" for k, v in results.items() if k.startswith("t_rel/")
        )
        t_rel = float(results["t_rel_mean"])
        # Lightning validates inside the loop of the batch that just ended, before counting it
        line = (
            f"validation at step {self.global_step} (batch {self._batch_count()}, "
            f"epoch {self.current_epoch}): mean t_rel "
            f"{t_rel:.2f} % ({per_seq}), mean r_rel {float(results['r_rel_mean']):.2f} deg/100 m"
            f"{' (no 100 m segment)' if math.isnan(t_rel) else ''}; RPE per pair "
            f"{float(results['rpe_t_mean']):.3f} m, {float(results['rpe_r_mean']):.3f} deg"
        )
        bar = self.trainer.progress_bar_callback
        (bar.print if bar is not None and bar.is_enabled else print)(line)

    def _log_trajectories(self, metric: Any) -> None:
        """``val/trajectory/<seq>`` images at the optimizer step, drawn as every trajectory picture
        of the project: the KITTI camera-0 top view, x/z (the metric chains LiDAR-frame poses:
        converted with each sequence's ``Tr`` of the validation shards)."""
        from dvlo4d.evaluation.viz import camera_trajectory, plot_trajectory

        tb = next((lg for lg in self.loggers if isinstance(lg, L.pytorch.loggers.TensorBoardLogger)), None)
        if tb is None:
            return
        for seq, (gt, est) in metric.trajectories().items():
            Tr = self._val_tr(seq)
            fig = plot_trajectory(
                camera_trajectory(gt, Tr), {"DVLO4D": camera_trajectory(est, Tr)}, title=f"sequence {seq}"
            )
            tb.experiment.add_figure(f"val/trajectory/{seq}", fig, global_step=self.global_step)

    def _val_tr(self, seq: str) -> Any:
        """The LiDAR -> camera-0 ``Tr`` of a validation sequence from its shard manifest (None
        where it cannot be read: :func:`~dvlo4d.evaluation.viz.camera_trajectory` then uses the
        KITTI axes)."""
        try:
            from dvlo4d.data.shards import ShardSet

            return ShardSet(self.cfg.data.val_shards).sequences[seq]["Tr"]
        except Exception:  # noqa: BLE001 - a picture is not worth failing validation for
            return None
