"""How well a network measures the motion of fixed pairs: the correlation of predicted and true
forward motion (LiDAR x) and yaw, and the normalised RMSE (RMSE / spread of the truth: 1 is no
better than predicting the mean), of the refined pose and of every level's pose; and the RMSE of
the per-pair rotation error (the angle of ``inv(T_pred) T_true``, float64 atan2) beside zero
rotation's (the angle of ``T_true``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

    from dvlo4d.model.frame_inputs import FrameInputs

METRICS = ("forward_corr", "forward_nrmse", "yaw_corr", "yaw_nrmse")


def estimate_pairs(module: Any, prev: FrameInputs, cur: FrameInputs) -> Any:
    """The network's output for batched pairs (:func:`~dvlo4d.benchmarks.registration.pairs.batch_of`),
    each with empty memory banks."""
    return module.net(prev, cur, module.net.init_memory(prev.batch_size))


def pair_scores(
    pred_x: np.ndarray,
    true_x: np.ndarray,
    pred_yaw: np.ndarray,
    true_yaw: np.ndarray,
    pred_R: np.ndarray | None = None,
    true_R: np.ndarray | None = None,
) -> dict:
    """Correlation and normalised RMSE (RMSE / std of the truth) of forward motion and yaw; with
    the rotations pred_R, true_R (N, 3, 3) also ``rot_rmse_deg`` (the RMSE of the angle of
    ``pred_R^T true_R``) and ``rot_rmse_zero_deg`` (zero rotation's: of ``true_R``)."""
    from dvlo4d.evaluation.probe import correlation
    from dvlo4d.metrics import rotation_angle_deg

    def nrmse(p: np.ndarray, t: np.ndarray) -> float:
        return float(np.sqrt(np.mean((p - t) ** 2)) / t.std()) if t.std() > 0 else float("nan")

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.square(a))))

    scores = {
        "forward_corr": correlation(pred_x, true_x),
        "forward_nrmse": nrmse(pred_x, true_x),
        "yaw_corr": correlation(pred_yaw, true_yaw),
        "yaw_nrmse": nrmse(pred_yaw, true_yaw),
    }
    if pred_R is not None and true_R is not None:
        pred_R, true_R = np.asarray(pred_R, np.float64), np.asarray(true_R, np.float64)
        scores["rot_rmse_deg"] = rms(rotation_angle_deg(np.swapaxes(pred_R, -1, -2) @ true_R))
        scores["rot_rmse_zero_deg"] = rms(rotation_angle_deg(true_R))
    return scores


def score(module: Any, batches: list[tuple[tuple, tuple, torch.Tensor]]) -> dict:
    """:func:`pair_scores` of the refined pose on fixed batches (eval mode, empty banks), and under
    ``levels`` those of each level's pose (``l3`` ... ``l0``, coarsest first)."""
    import torch

    from dvlo4d.evaluation.probe import yaw_deg
    from dvlo4d.geometry import quat_to_matrix

    was_training = module.training
    module.eval()
    px, tx, pyaw, tyaw, lx, lyaw, pR, tR, lR = [], [], [], [], [], [], [], [], []
    try:
        for prev, cur, T in batches:
            with torch.no_grad():
                out = estimate_pairs(module, prev, cur)
            px.append(out.t_re[:, 0].numpy())
            tx.append(T[:, 0, 3].numpy())
            pR.append(quat_to_matrix(out.q_re.double()).numpy())  # float64: 0.01-deg errors are real
            tR.append(T[:, :3, :3].double().numpy())
            pyaw.append(yaw_deg(pR[-1]))
            tyaw.append(yaw_deg(tR[-1]))
            lx.append([t[:, 0].numpy() for t in out.t])
            lR.append([quat_to_matrix(q.double()).numpy() for q in out.q])
            lyaw.append([yaw_deg(R) for R in lR[-1]])
    finally:
        module.train(was_training)
    truth = [np.concatenate(a) for a in (tx, tyaw, tR)]
    levels = len(lx[0])
    per_level = {
        f"l{levels - 1 - l}": pair_scores(
            np.concatenate([b[l] for b in lx]),
            truth[0],
            np.concatenate([b[l] for b in lyaw]),
            truth[1],
            np.concatenate([b[l] for b in lR]),
            truth[2],
        )
        for l in range(levels)
    }
    refined = pair_scores(np.concatenate(px), truth[0], np.concatenate(pyaw), truth[1], np.concatenate(pR), truth[2])
    return refined | {"levels": per_level}
