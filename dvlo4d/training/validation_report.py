"""What a validation shows a person: one console line, and the trajectories in TensorBoard.

:class:`~dvlo4d.training.lit.DVLO4DModule` scores and logs the validation's figures
(``val/...``); this callback, on rank 0 after each validation of a fit (not the sanity check),
prints the line and draws the ``val/trajectory/<seq>`` images, both keyed by the optimizer step
as every logged point (``global_step``, docs/DASHBOARDS.md).
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch


def batches_done(trainer: L.Trainer | None) -> int:
    """Training batches done in this run so far, the one ending now included (Lightning
    validates inside the loop of the batch that just ended, before counting it)."""
    loop = trainer.fit_loop.epoch_loop if trainer is not None else None
    return int(getattr(loop, "_batches_that_stepped", 0)) + 1 if loop is not None else 0


def validation_line(results: dict[str, torch.Tensor], step: int, batch: int, epoch: int) -> str:
    """The console line of a validation: the mean t_rel and each sequence's (the bar keeps the
    loss), the mean r_rel and the mean per-pair RPE, at the optimizer step with the batch count
    beside it. Sequences shorter than KITTI's shortest segment (100 m) have no t_rel: the line
    says so, and the RPE is then the figure to follow."""
    per_seq = ", ".join(f"{k.split('/', 1)[1]}: {float(v):.1f}" for k, v in results.items() if k.startswith("t_rel/"))
    t_rel = float(results["t_rel_mean"])
    return (
        f"validation at step {step} (batch {batch}, epoch {epoch}): mean t_rel "
        f"{t_rel:.2f} % ({per_seq}), mean r_rel {float(results['r_rel_mean']):.2f} deg/100 m"
        f"{' (no 100 m segment)' if math.isnan(t_rel) else ''}; RPE per pair "
        f"{float(results['rpe_t_mean']):.3f} m, {float(results['rpe_r_mean']):.3f} deg"
    )


class ValidationReport(L.Callback):
    """The console line and the ``val/trajectory/<seq>`` images of each validation of a fit,
    drawn as every trajectory picture of the project: the KITTI camera-0 top view, x/z, with each
    sequence's LiDAR -> camera-0 ``Tr`` from the manifest of the validation shards the
    datamodule opened (:class:`~dvlo4d.data.datamodule.ClipDataModule`)."""

    def on_validation_end(self, trainer: L.Trainer, pl_module: Any) -> None:
        validation = getattr(pl_module, "validation", None)
        results = validation.results if validation is not None else None
        if trainer.global_rank != 0 or trainer.sanity_checking or not results:
            return
        line = validation_line(results, trainer.global_step, batches_done(trainer), trainer.current_epoch)
        bar = trainer.progress_bar_callback
        (bar.print if bar is not None and bar.is_enabled else print)(line)
        tb = next((lg for lg in trainer.loggers if isinstance(lg, L.pytorch.loggers.TensorBoardLogger)), None)
        if tb is None:
            return
        from dvlo4d.evaluation.viz import camera_trajectory, plot_trajectory

        shards = getattr(trainer.datamodule, "eval_shards", {}).get("val")
        for seq, (gt, est) in validation.metric.trajectories().items():
            # no Tr (another datamodule): camera_trajectory uses the KITTI axes
            Tr = shards.sequences[seq]["Tr"] if shards is not None and seq in shards.sequences else None
            fig = plot_trajectory(
                camera_trajectory(gt, Tr), {"DVLO4D": camera_trajectory(est, Tr)}, title=f"sequence {seq}"
            )
            tb.experiment.add_figure(f"val/trajectory/{seq}", fig, global_step=trainer.global_step)
