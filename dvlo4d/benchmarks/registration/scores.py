"""How well a network measures the motion of fixed pairs: the correlation of predicted and true
forward motion (LiDAR x) and yaw, and the normalised RMSE (RMSE / spread of the truth: 1 is no
better than predicting the mean), of the refined pose and of every level's pose.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

METRICS = ("forward_corr", "forward_nrmse", "yaw_corr", "yaw_nrmse")


def estimate_pairs(module: Any, prev: tuple, cur: tuple) -> Any:
    """The network's output for batched pairs (:func:`~dvlo4d.benchmarks.registration.pairs.batch_of`),
    each with empty memory banks."""
    return module.net(
        prev[0], cur[0], prev[1], cur[1], prev[2], cur[2], prev[3], module.net.init_memory(prev[0].shape[0])
    )


def pair_scores(pred_x: np.ndarray, true_x: np.ndarray, pred_yaw: np.ndarray, true_yaw: np.ndarray) -> dict:
    """Correlation and normalised RMSE (RMSE / std of the truth) of forward motion and yaw."""
    from dvlo4d.evaluation.probe import correlation

    def nrmse(p: np.ndarray, t: np.ndarray) -> float:
        return float(np.sqrt(np.mean((p - t) ** 2)) / t.std()) if t.std() > 0 else float("nan")

    return {
        "forward_corr": correlation(pred_x, true_x),
        "forward_nrmse": nrmse(pred_x, true_x),
        "yaw_corr": correlation(pred_yaw, true_yaw),
        "yaw_nrmse": nrmse(pred_yaw, true_yaw),
    }


def score(module: Any, batches: list[tuple[tuple, tuple, torch.Tensor]]) -> dict:
    """:func:`pair_scores` of the refined pose on fixed batches (eval mode, empty banks), and under
    ``levels`` those of each level's pose (``l3`` ... ``l0``, coarsest first)."""
    import torch

    from dvlo4d.evaluation.probe import yaw_deg
    from dvlo4d.geometry import quat_to_matrix

    was_training = module.training
    module.eval()
    px, tx, pyaw, tyaw, lx, lyaw = [], [], [], [], [], []
    try:
        for prev, cur, T in batches:
            with torch.no_grad():
                out = estimate_pairs(module, prev, cur)
            px.append(out.t_re[:, 0].numpy())
            tx.append(T[:, 0, 3].numpy())
            pyaw.append(yaw_deg(quat_to_matrix(out.q_re).numpy()))
            tyaw.append(yaw_deg(T[:, :3, :3].numpy()))
            lx.append([t[:, 0].numpy() for t in out.t])
            lyaw.append([yaw_deg(quat_to_matrix(q).numpy()) for q in out.q])
    finally:
        module.train(was_training)
    truth = [np.concatenate(a) for a in (tx, tyaw)]
    levels = len(lx[0])
    per_level = {
        f"l{levels - 1 - l}": pair_scores(
            np.concatenate([b[l] for b in lx]), truth[0], np.concatenate([b[l] for b in lyaw]), truth[1]
        )
        for l in range(levels)
    }
    return pair_scores(np.concatenate(px), truth[0], np.concatenate(pyaw), truth[1]) | {"levels": per_level}
