"""torchmetrics wrapper of the KITTI odometry metric for validation/test loops (DDP-safe).

Each ``update`` stores, per frame pair, the sequence (as an int code), the pair's frame index and
the predicted and ground-truth relative poses. All states are 1-D float64 lists concatenated
across ranks (``dist_reduce_fx="cat"``); a rank that saw nothing contributes an empty tensor,
which is why every state is 1-D and of one dtype. ``compute`` sorts by (sequence, frame),
drops duplicates (a DistributedSampler repeats samples to even out the ranks), chains the
relative poses into trajectories and scores them with :mod:`dvlo4d.metrics`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torchmetrics import Metric

from dvlo4d.geometry import accumulate_poses, lidar_to_cam
from dvlo4d.metrics import kitti_odometry_errors, mean_of_sequences, rpe

__all__ = ["encode_sequence", "decode_sequence", "OdometryMetric"]

_MAX_SEQ_BYTES = 6  # 48 bits: exact in a float64 state


def encode_sequence(seq: str) -> int:
    """A sequence id (UTF-8, 1..6 bytes, no NUL) as an int, the same on every rank."""
    raw = seq.encode("utf-8")
    if not 0 < len(raw) <= _MAX_SEQ_BYTES or b"\0" in raw:
        raise ValueError(f"sequence id {seq!r} must be 1 to {_MAX_SEQ_BYTES} UTF-8 bytes without NUL")
    return int.from_bytes(raw, "big")


def decode_sequence(code: int) -> str:
    """Inverse of :func:`encode_sequence`."""
    return int(code).to_bytes(_MAX_SEQ_BYTES, "big").lstrip(b"\0").decode("utf-8")


class OdometryMetric(Metric):
    """Per-sequence and mean KITTI t_rel (%) / r_rel (deg/100 m), plus RPE over one frame pair.

    ``update(seq_ids, frame_idx, pred, gt)``: ``seq_ids`` B sequence ids (strings such as "07")
    or their :func:`encode_sequence` codes (B,); ``frame_idx`` (B,) a frame index that orders the
    pairs of a sequence (e.g. the pair's last frame; one value per pair); ``pred``, ``gt``
    (B, 4, 4) relative poses (LiDAR frame for the model). ``tr``: optional ``{seq: (4, 4) or (3, 4) velodyne->cam0}``; trajectories of
    those sequences are converted to camera 0 (``Tr @ P @ inv(Tr)``) before scoring, as the
    devkit scores KITTI's camera-0 files. Trajectories start at the identity.

    ``compute()`` returns ``{"t_rel/<seq>", "r_rel/<seq>", "rpe_t/<seq>" (m, RMSE),
    "rpe_r/<seq>" (deg, RMSE), "t_rel_mean", "r_rel_mean"}`` as 0-d float64 tensors; the means
    are the plain mean over sequences (the paper's Table I); a sequence shorter than 100 m
    gives NaN (with a warning).
    """

    full_state_update = False
    higher_is_better = False

    def __init__(self, tr: Mapping[str, np.ndarray | torch.Tensor] | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.set_dtype(torch.float64)  # the empty tensor of an idle rank gets this dtype
        self._tr = {k: torch.as_tensor(v, dtype=torch.float64).cpu() for k, v in (tr or {}).items()}
        for name in ("seq_ids", "frame_idx", "rel_pred", "rel_gt"):
            self.add_state(name, default=[], dist_reduce_fx="cat")
        self._scored: dict[str, tuple[np.ndarray, np.ndarray]] | None = None  # of the last compute()

    def _apply(self, fn: Callable, *args: Any, **kwargs: Any) -> OdometryMetric:
        """``.to(device)`` resets torchmetrics' dtype to that of a float32 dummy; the idle rank's
        empty state must stay float64 (a float32 one breaks the gather: "Received data size
        doesn't match expected size", seen with more DDP ranks than validation sequences)."""
        out = super()._apply(fn, *args, **kwargs)
        out._dtype = torch.float64
        return out

    def update(
        self, seq_ids: list[str] | torch.Tensor, frame_idx: torch.Tensor, pred: torch.Tensor, gt: torch.Tensor
    ) -> None:
        """Store one batch of B pairs; ``pred``, ``gt`` (B, 4, 4)."""
        self._scored = None
        if not isinstance(seq_ids, torch.Tensor):
            seq_ids = torch.tensor([encode_sequence(s) for s in seq_ids], dtype=torch.int64)
        b = pred.shape[0]
        if (
            pred.shape != (b, 4, 4)
            or gt.shape != (b, 4, 4)
            or seq_ids.shape != (b,)
            or frame_idx.reshape(-1).shape != (b,)
        ):
            raise ValueError(
                f"update: expected seq_ids (B,), frame_idx (B,), pred and gt (B, 4, 4); got {tuple(seq_ids.shape)}, "
                f"{tuple(frame_idx.shape)}, {tuple(pred.shape)}, {tuple(gt.shape)}"
            )
        f64 = dict(device=self.device, dtype=torch.float64)
        self.seq_ids.append(seq_ids.detach().to(**f64))
        self.frame_idx.append(frame_idx.detach().reshape(-1).to(**f64))
        self.rel_pred.append(pred.detach().to(**f64).reshape(-1))  # (B*16,)
        self.rel_gt.append(gt.detach().to(**f64).reshape(-1))

    @staticmethod
    def _cat(state: list[torch.Tensor] | torch.Tensor) -> torch.Tensor:
        if isinstance(state, torch.Tensor):
            return state.cpu()
        return torch.cat([s.cpu() for s in state]) if state else torch.zeros(0, dtype=torch.float64)

    def trajectories(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``{seq: (gt (N+1, 4, 4), pred (N+1, 4, 4))}`` float64, sorted by sequence id, in the
        scoring frame (camera 0 for sequences given in ``tr``).

        After ``compute()`` these are the trajectories it scored (all ranks' pairs); no
        communication happens here, so rank 0 alone may call it. Before any ``compute()`` since
        the last ``reset()`` they are built from this rank's own pairs."""
        if self._scored is None:
            return self._trajectories()
        return self._scored

    def reset(self) -> None:
        super().reset()
        self._scored = None

    def _trajectories(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """:meth:`trajectories` from the states as they are (synced or local)."""
        seq = self._cat(self.seq_ids).round().to(torch.int64).numpy()  # (M,)
        frame = self._cat(self.frame_idx).round().to(torch.int64).numpy()
        pred = self._cat(self.rel_pred).reshape(-1, 4, 4)  # (M, 4, 4)
        gt = self._cat(self.rel_gt).reshape(-1, 4, 4)
        order = np.lexsort((frame, seq))
        keep = (
            order[np.concatenate([[True], (np.diff(seq[order]) != 0) | (np.diff(frame[order]) != 0)])]
            if order.size
            else order
        )
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for code in np.unique(seq[keep]):
            idx = keep[seq[keep] == code]
            name = decode_sequence(int(code))
            steps = np.unique(np.diff(frame[idx]))
            if steps.size > 1:
                warnings.warn(
                    f"sequence {name}: frame pairs are not evenly spaced (steps {steps.tolist()}); "
                    "the trajectory chains the pairs present",
                    RuntimeWarning,
                    stacklevel=2,
                )
            ti = torch.from_numpy(idx)
            traj_gt, traj_pred = accumulate_poses(gt[ti]), accumulate_poses(pred[ti])  # (n+1, 4, 4)
            if name in self._tr:
                traj_gt, traj_pred = lidar_to_cam(traj_gt, self._tr[name]), lidar_to_cam(traj_pred, self._tr[name])
            out[name] = (traj_gt.numpy(), traj_pred.numpy())
        return dict(sorted(out.items()))

    def compute(self) -> dict[str, torch.Tensor]:
        trajs = self._trajectories()  # compute() has synced the states already
        self._scored = trajs
        if not trajs:
            warnings.warn(
                "OdometryMetric.compute: no pair was seen on any rank; the means are NaN", RuntimeWarning, stacklevel=2
            )
        values: dict[str, float] = {}
        kitti = {}
        rpes = {}
        for name, (g, p) in trajs.items():
            kitti[name] = kitti_odometry_errors(g, p)
            rpes[name] = rpe(g, p)
            values[f"t_rel/{name}"] = kitti[name].t_rel
            values[f"r_rel/{name}"] = kitti[name].r_rel
            values[f"rpe_t/{name}"] = rpes[name].trans_rmse
            values[f"rpe_r/{name}"] = rpes[name].rot_rmse
        values["t_rel_mean"], values["r_rel_mean"] = mean_of_sequences(kitti)
        values["rpe_t_mean"] = float(np.mean([r.trans_rmse for r in rpes.values()])) if rpes else math.nan
        values["rpe_r_mean"] = float(np.mean([r.rot_rmse for r in rpes.values()])) if rpes else math.nan
        return {k: torch.tensor(v, dtype=torch.float64) for k, v in values.items()}
