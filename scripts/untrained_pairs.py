"""Untrained paper-size networks on kitti-preset validation pairs: what each pose path of the
refinement levels registers before any training.

The networks are ``kitti_paper`` with ``model.fusion=none`` (no images: untrained, the fusion only
perturbs the confidences) and each pose path; the pairs are 16 of sequence 33 of the kitti preset
(seed 2000, the validation world of docs/PAPER_SCALE.md): its 8 largest turns and 8 spread pairs,
each alone with empty memory. Printed per path (JSON): the RMSE of the per-pair rotation error
(float64 atan2, ``dvlo4d.metrics.rotation_angle_deg``), the mean translation error and the forward
time per pair (one torch thread), beside zero motion's. Run from a clone with the project installed
(about 5 minutes on one core):

    python scripts/untrained_pairs.py > docs/paper_scale/untrained_pairs.json
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np
import torch

from dvlo4d.config import load_config
from dvlo4d.data.synth.generate import SynthSequence
from dvlo4d.data.transforms import project_scan, range_crop
from dvlo4d.geometry import qt_to_matrix
from dvlo4d.metrics import rotation_angle_deg
from dvlo4d.model.network import DVLO4D

PATHS = {  # name: (overrides, range crop in metres, 0 = none)
    "procrustes (kitti_solver)": (["model.pose_solver=procrustes"], 30.0),
    "procrustes x3, input": (
        ["model.pose_solver=procrustes", "model.solver_iterations=3", "model.fine_cost_target=input"],
        30.0,
    ),
    "point_to_plane x3, crop 30": (["model.pose_solver=point_to_plane", "model.solver_iterations=3"], 30.0),
    "point_to_plane x3, no crop": (["model.pose_solver=point_to_plane", "model.solver_iterations=3"], 0.0),
}


def scores(truth: np.ndarray, est: np.ndarray) -> dict:
    """RMSE of the rotation angle (deg) and mean translation (m) of ``inv(est) truth`` (K, 4, 4)."""
    err = np.linalg.solve(est, truth)
    return {
        "rot_rmse_deg": float(np.sqrt(np.mean(rotation_angle_deg(err) ** 2))),
        "t_err_m": float(np.linalg.norm(err[:, :3, 3], axis=1).mean()),
    }


def main() -> None:
    torch.set_num_threads(1)
    seq = SynthSequence("kitti", "33", 120, seed=2000)
    poses = [seq.lidar_pose(i) for i in range(120)]
    rel = [np.linalg.solve(poses[i - 1], poses[i]) for i in range(1, 120)]  # rel[k]: frame k+1 into k
    yaw = np.array([abs(math.degrees(math.atan2(T[1, 0], T[0, 0]))) for T in rel])
    pick = sorted(np.argsort(-yaw)[:8].tolist() + list(range(10, 90, 10)))
    scans = {i: seq.frame(i).scan[:, :3].astype(np.float32) for k in pick for i in (k, k + 1)}

    def grid(i: int, crop: float) -> torch.Tensor:
        return project_scan(range_crop(scans[i], crop), 64, 1800, 2.0, -24.8)[None]  # (1, 3, 64, 1800)

    truth = np.stack([rel[k] for k in pick])
    rows = {"zero motion": scores(truth, np.repeat(np.eye(4)[None], len(pick), 0))}
    for name, (overrides, crop) in PATHS.items():
        torch.manual_seed(0)
        net = DVLO4D(load_config("kitti_paper", [*overrides, "model.fusion=none"]).model).eval()
        est, tic = [], time.perf_counter()
        with torch.no_grad():
            for k in pick:
                out = net(grid(k, crop), grid(k + 1, crop), None, None, None, None, None, net.init_memory(1))
                est.append(qt_to_matrix(out.q_re.double(), out.t_re.double())[0].numpy())
        rows[name] = scores(truth, np.stack(est)) | {"s_per_pair": round((time.perf_counter() - tic) / len(pick), 2)}
        print(name, rows[name], file=sys.stderr, flush=True)
    print(json.dumps({"pairs": [int(k) for k in pick], "max_yaw_deg": float(yaw.max()), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
