"""Trajectory metrics: the KITTI odometry devkit's t_rel / r_rel, ATE and RPE.

Every function takes numpy arrays or torch tensors (any float dtype, any device), computes in
float64 numpy and returns plain Python floats / numpy arrays. Trajectories are (N, 4, 4) (or
(N, 3, 4)) poses in one common frame; KITTI files are camera-0 poses, and the devkit scores
them in that frame, so score camera-0 trajectories when comparing with published numbers
(:func:`dvlo4d.geometry.lidar_to_cam` converts LiDAR-frame poses).

KITTI odometry metric (re-implemented from the devkit's description, ``evaluate_odometry``):

* ``dist[i]`` is the cumulative length of the ground-truth path up to frame ``i``: the sum of
  the norms of the differences of consecutive ground-truth positions (``dist[0] = 0``).
* Segments start at every 10th frame (``first = 0, 10, 20, ...``) and have the nominal lengths
  100, 200, ..., 800 m; the last frame of a segment is the first ``i`` with
  ``dist[i] > dist[first] + length``; a (first, length) with no such frame is skipped.
* The error of a segment is ``E = inv(inv(est[first]) est[last]) @ (inv(gt[first]) gt[last])``;
  its translation error is ``|t(E)| / length`` and its rotation error
  ``acos(clamp((trace(R(E)) - 1) / 2, -1, 1)) / length`` -- divided by the *nominal* length.
* t_rel is the mean translation error over all segments (of all lengths) in percent; r_rel the
  mean rotation error. The devkit works in rad/m; here r_rel is reported in **degrees per
  100 m** (rad/m x 180/pi x 100), the unit of the paper's Table I.
* The KITTI leaderboard number over several sequences is :func:`kitti_odometry_errors_pooled`
  (segments of all sequences pooled before averaging); the paper's "mean (07-10)" is
  :func:`mean_of_sequences` (plain mean of the per-sequence figures).

Deviation from the devkit: it stores distances and errors in single precision; this module
uses float64 throughout (a segment end can differ only when a distance lies within float32
rounding, ~1e-5 m, of ``dist[first] + length``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor

__all__ = [
    "SEGMENT_LENGTHS",
    "SEGMENT_STEP",
    "SegmentErrors",
    "LengthErrors",
    "OdometryErrors",
    "AteResult",
    "RpeResult",
    "as_poses",
    "trajectory_distances",
    "kitti_segment_errors",
    "summarize_segments",
    "kitti_odometry_errors",
    "kitti_odometry_errors_pooled",
    "mean_of_sequences",
    "umeyama_alignment",
    "align_trajectory",
    "ate",
    "rpe",
]

SEGMENT_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
SEGMENT_STEP = 10  # frames between segment starts (one second at 10 Hz)
_RAD_PER_M_TO_DEG_PER_100M = 180.0 / math.pi * 100.0


def as_poses(poses: ArrayLike, name: str = "poses") -> np.ndarray:
    """float64 numpy (N, 4, 4) of (N, 4, 4) or (N, 3, 4) poses (numpy or torch, any device)."""
    if isinstance(poses, torch.Tensor):
        poses = poses.detach().to("cpu", torch.float64).numpy()
    a = np.asarray(poses, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name}: expected (N, 4, 4) or (N, 3, 4) poses, got shape {a.shape}")
    if a.shape[1] == 3:
        out = np.zeros((a.shape[0], 4, 4))
        out[:, :3] = a
        out[:, 3, 3] = 1.0
        a = out
    return a


def _check_pair(gt: ArrayLike, est: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    g, e = as_poses(gt, "gt"), as_poses(est, "est")
    if g.shape[0] != e.shape[0]:
        raise ValueError(f"gt has {g.shape[0]} poses but est has {e.shape[0]}; they must match frame for frame")
    return g, e


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    """Devkit rotation angle (...,) in radians: ``acos(clamp((trace - 1) / 2, -1, 1))``."""
    d = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def rotation_angle_deg(R: ArrayLike) -> np.ndarray:
    """Rotation angle in degrees (...,) of rotation matrices (..., 3, 3) (or the rotation block of
    4 x 4), in float64 by ``atan2(|vee(R - R^T)| / 2, (trace - 1) / 2)``. Unlike the devkit's
    ``acos((trace - 1) / 2)``, whose slope is infinite at zero (float32 matrices alone give up to
    ~0.01 deg there), it resolves small angles to the rounding of the matrix entries."""
    R = np.asarray(R.detach().cpu() if isinstance(R, torch.Tensor) else R, dtype=np.float64)[..., :3, :3]
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.degrees(np.arctan2(0.5 * np.linalg.norm(v, axis=-1), cos))


def _delta(P: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``inv(P[i]) @ P[j]`` (K, 4, 4) with a general solve (KITTI matrices are not exactly rigid)."""
    return np.linalg.solve(P[i], P[j])


# ----------------------------------------------------------------------------- KITTI t_rel / r_rel


@dataclass(frozen=True)
class SegmentErrors:
    """The devkit's per-segment errors, one entry per (first frame, length) segment (K,).

    ``t_err`` is in m/m (a fraction, not percent), ``r_err`` in rad/m, both over the nominal
    ``length``; ``speed`` (m/s, assuming 10 Hz) is what the devkit also records, unused in t_rel.
    """

    first_frame: np.ndarray  # (K,) int64
    last_frame: np.ndarray  # (K,) int64
    length: np.ndarray  # (K,) float64, m
    t_err: np.ndarray  # (K,) float64, m/m
    r_err: np.ndarray  # (K,) float64, rad/m
    speed: np.ndarray  # (K,) float64, m/s

    def __len__(self) -> int:
        return int(self.t_err.shape[0])

    @staticmethod
    def concatenate(parts: Sequence[SegmentErrors]) -> SegmentErrors:
        """All segments of several sequences in one table (frame indices stay per sequence)."""
        names = ("first_frame", "last_frame", "length", "t_err", "r_err", "speed")
        if not parts:
            empty = {n: np.zeros(0, np.int64 if n.endswith("frame") else np.float64) for n in names}
            return SegmentErrors(**empty)
        return SegmentErrors(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})


@dataclass(frozen=True)
class LengthErrors:
    """Mean errors of the segments of one nominal length (NaN when there are none)."""

    length: float  # m
    t_rel: float  # percent
    r_rel: float  # deg / 100 m
    num_segments: int


@dataclass(frozen=True)
class OdometryErrors:
    """KITTI odometry result: t_rel (%), r_rel (deg/100 m), segment count, per-length table."""

    t_rel: float  # percent; NaN when there is no segment
    r_rel: float  # deg / 100 m; NaN when there is no segment
    num_segments: int
    per_length: dict[float, LengthErrors]
    segments: SegmentErrors = field(repr=False)

    def as_dict(self) -> dict:
        """JSON-ready summary (no per-segment arrays)."""
        return {
            "t_rel": self.t_rel,
            "r_rel": self.r_rel,
            "num_segments": self.num_segments,
            "per_length": {
                f"{int(le.length)}": {"t_rel": le.t_rel, "r_rel": le.r_rel, "num_segments": le.num_segments}
                for le in self.per_length.values()
            },
        }


def trajectory_distances(poses: ArrayLike) -> np.ndarray:
    """Cumulative path length (N,) in metres: ``dist[i] = sum_{k<=i} |p_k - p_{k-1}|``, ``dist[0] = 0``."""
    P = as_poses(poses)
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)  # (N-1,)
    return np.concatenate([[0.0], np.cumsum(steps)])


def kitti_segment_errors(
    gt: ArrayLike, est: ArrayLike, lengths: Sequence[float] = SEGMENT_LENGTHS, step: int = SEGMENT_STEP
) -> SegmentErrors:
    """The devkit's segment errors of one sequence, ordered by first frame then length.

    ``gt``, ``est``: (N, 4, 4) poses, frame for frame, in one frame (camera 0 for KITTI).
    """
    g, e = _check_pair(gt, est)
    dist = trajectory_distances(g)  # (N,)
    n = dist.shape[0]
    first = np.arange(0, n, step)  # (F,)
    lens = np.asarray(lengths, dtype=np.float64)  # (L,)
    # first index with dist > dist[first] + len; dist is non-decreasing, so this is a bisection
    last = np.searchsorted(dist, dist[first][:, None] + lens[None, :], side="right")  # (F, L)
    ok = last < n
    fi = np.broadcast_to(first[:, None], last.shape)[ok]  # (K,) row-major: by first frame, then length
    li = last[ok]
    le = np.broadcast_to(lens[None, :], last.shape)[ok]
    d_gt = _delta(g, fi, li)  # (K, 4, 4)
    d_est = _delta(e, fi, li)
    err = np.linalg.solve(d_est, d_gt)  # inv(d_est) @ d_gt
    return SegmentErrors(
        first_frame=fi.astype(np.int64),
        last_frame=li.astype(np.int64),
        length=le.copy(),
        t_err=np.linalg.norm(err[:, :3, 3], axis=1) / le,
        r_err=_rotation_angle(err) / le,
        speed=le / (0.1 * (li - fi + 1)),
    )


def summarize_segments(
    segments: SegmentErrors, lengths: Sequence[float] = SEGMENT_LENGTHS, what: str = "trajectory"
) -> OdometryErrors:
    """Mean t_rel (%) / r_rel (deg/100 m) of a set of segments, overall and per length.

    No segment at all gives NaN figures and a ``RuntimeWarning`` naming ``what``.
    """
    per_length: dict[float, LengthErrors] = {}
    for length in lengths:
        m = segments.length == length
        k = int(m.sum())
        per_length[float(length)] = LengthErrors(
            length=float(length),
            t_rel=float(segments.t_err[m].mean() * 100.0) if k else math.nan,
            r_rel=float(segments.r_err[m].mean() * _RAD_PER_M_TO_DEG_PER_100M) if k else math.nan,
            num_segments=k,
        )
    k = len(segments)
    if k == 0:
        warnings.warn(
            f"{what}: no KITTI segment (the ground-truth path is shorter than {min(lengths):g} m); t_rel and r_rel are NaN",
            RuntimeWarning,
            stacklevel=3,
        )
    return OdometryErrors(
        t_rel=float(segments.t_err.mean() * 100.0) if k else math.nan,
        r_rel=float(segments.r_err.mean() * _RAD_PER_M_TO_DEG_PER_100M) if k else math.nan,
        num_segments=k,
        per_length=per_length,
        segments=segments,
    )


def kitti_odometry_errors(
    gt: ArrayLike, est: ArrayLike, lengths: Sequence[float] = SEGMENT_LENGTHS, step: int = SEGMENT_STEP
) -> OdometryErrors:
    """KITTI t_rel (%) and r_rel (deg/100 m) of one sequence, exactly as the devkit averages them.

    ``gt``, ``est``: (N, 4, 4) poses in one frame. Fewer than one segment: NaN plus a warning.
    """
    return summarize_segments(kitti_segment_errors(gt, est, lengths, step), lengths)


def kitti_odometry_errors_pooled(
    pairs: Mapping[str, tuple[ArrayLike, ArrayLike]] | Sequence[tuple[ArrayLike, ArrayLike]],
    lengths: Sequence[float] = SEGMENT_LENGTHS,
    step: int = SEGMENT_STEP,
) -> OdometryErrors:
    """The leaderboard figure over several sequences: all segments pooled, then averaged.

    ``pairs``: ``{seq: (gt, est)}`` or a list of ``(gt, est)``. Longer sequences weigh more
    (they have more segments); compare :func:`mean_of_sequences`.
    """
    items = list(pairs.values()) if isinstance(pairs, Mapping) else list(pairs)
    segs = SegmentErrors.concatenate([kitti_segment_errors(g, e, lengths, step) for g, e in items])
    return summarize_segments(segs, lengths, what=f"{len(items)} pooled sequences")


def mean_of_sequences(results: Mapping[str, OdometryErrors] | Sequence[OdometryErrors]) -> tuple[float, float]:
    """Plain mean of the per-sequence (t_rel %, r_rel deg/100 m): the paper's "mean (07-10)".

    A sequence without segments (NaN) makes the mean NaN; no sequence gives NaN.
    """
    items = list(results.values()) if isinstance(results, Mapping) else list(results)
    if not items:
        return math.nan, math.nan
    return float(np.mean([r.t_rel for r in items])), float(np.mean([r.r_rel for r in items]))


# ----------------------------------------------------------------------------- ATE / RPE


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error (m) of positions after alignment ``est -> s R est + t``."""

    rmse: float
    mean: float
    median: float
    max: float
    align: str
    scale: float
    alignment: np.ndarray  # (4, 4) [sR | t] applied to the estimate

    def as_dict(self) -> dict:
        return {
            "rmse": self.rmse,
            "mean": self.mean,
            "median": self.median,
            "max": self.max,
            "align": self.align,
            "scale": self.scale,
        }


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over ``delta`` frames: translation (m) and rotation (deg)."""

    delta: int
    num_pairs: int
    trans_mean: float
    trans_rmse: float
    rot_mean: float  # deg
    rot_rmse: float  # deg

    def as_dict(self) -> dict:
        return {
            "delta": self.delta,
            "num_pairs": self.num_pairs,
            "trans_mean": self.trans_mean,
            "trans_rmse": self.trans_rmse,
            "rot_mean": self.rot_mean,
            "rot_rmse": self.rot_rmse,
        }


def umeyama_alignment(src: ArrayLike, dst: ArrayLike, with_scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares ``(s, R (3, 3), t (3,))`` minimising ``sum |dst_i - (s R src_i + t)|^2``.

    ``src``, ``dst``: (N, 3) corresponding points. Umeyama (1991) with the reflection fix;
    ``with_scale=False`` fixes ``s = 1`` (SE(3)). When ``src`` is a single point repeated the
    rotation is undetermined: ``R = I`` and, with scale, ``s = 0`` (the minimiser).
    """
    a = np.asarray(src.detach().cpu() if isinstance(src, torch.Tensor) else src, dtype=np.float64)
    b = np.asarray(dst.detach().cpu() if isinstance(dst, torch.Tensor) else dst, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"umeyama_alignment: expected two (N, 3) arrays with N >= 1, got {a.shape} and {b.shape}")
    mu_a, mu_b = a.mean(0), b.mean(0)
    ac, bc = a - mu_a, b - mu_b
    var_a = float((ac * ac).sum(1).mean())
    if var_a == 0.0:
        s = 0.0 if with_scale else 1.0
        R = np.eye(3)
        return s, R, mu_b - s * R @ mu_a
    cov = bc.T @ ac / a.shape[0]  # (3, 3)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_a) if with_scale else 1.0
    return s, R, mu_b - s * R @ mu_a


def _alignment(gt: np.ndarray, est: np.ndarray, align: str) -> tuple[float, np.ndarray]:
    """(scale, (4, 4) [sR | t]) aligning ``est`` positions to ``gt``."""
    if align not in ("se3", "sim3", "none"):
        raise ValueError(f"align must be 'se3', 'sim3' or 'none', got {align!r}")
    T = np.eye(4)
    if align == "none":
        return 1.0, T
    s, R, t = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=align == "sim3")
    T[:3, :3], T[:3, 3] = s * R, t
    return s, T


def align_trajectory(gt: ArrayLike, est: ArrayLike, align: Literal["se3", "sim3", "none"] = "se3") -> np.ndarray:
    """``est`` (N, 4, 4) moved onto ``gt`` by the ATE alignment: positions ``s R p + t``,
    orientations ``R R_i`` (for plots)."""
    g, e = _check_pair(gt, est)
    s, T = _alignment(g, e, align)
    out = e.copy()
    out[:, :3, 3] = e[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    if s > 0:
        out[:, :3, :3] = (T[:3, :3] / s) @ e[:, :3, :3]
    return out


def ate(gt: ArrayLike, est: ArrayLike, align: Literal["se3", "sim3", "none"] = "se3") -> AteResult:
    """Absolute trajectory error: statistics of ``|p_gt,i - (s R p_est,i + t)|`` (m).

    ``align``: "se3" (rigid Umeyama), "sim3" (with scale, for monocular methods), "none".
    """
    g, e = _check_pair(gt, est)
    if g.shape[0] == 0:
        raise ValueError("ate: empty trajectories")
    s, T = _alignment(g, e, align)
    moved = e[:, :3, 3] @ T[:3, :3].T + T[:3, 3]  # (N, 3)
    err = np.linalg.norm(g[:, :3, 3] - moved, axis=1)  # (N,)
    return AteResult(
        rmse=float(np.sqrt(np.mean(err**2))),
        mean=float(err.mean()),
        median=float(np.median(err)),
        max=float(err.max()),
        align=align,
        scale=float(s),
        alignment=T,
    )


def rpe(gt: ArrayLike, est: ArrayLike, delta: int = 1) -> RpeResult:
    """Relative pose error over ``delta`` frames.

    For every ``i`` the error is ``E_i = inv(inv(est_i) est_{i+delta}) @ (inv(gt_i) gt_{i+delta})``
    (the devkit's form); translation ``|t(E_i)|`` in m, rotation ``angle(E_i)`` in degrees
    (:func:`rotation_angle_deg`, float64 atan2: per-pair errors of 0.01 deg are real); mean and
    RMSE over ``i``. Too short a trajectory: NaN plus a warning.
    """
    if delta < 1:
        raise ValueError(f"rpe: delta must be >= 1, got {delta}")
    g, e = _check_pair(gt, est)
    n = g.shape[0] - delta
    if n <= 0:
        warnings.warn(
            f"rpe: {g.shape[0]} poses give no pair {delta} frames apart; figures are NaN", RuntimeWarning, stacklevel=2
        )
        return RpeResult(delta, 0, math.nan, math.nan, math.nan, math.nan)
    i = np.arange(n)
    err = np.linalg.solve(_delta(e, i, i + delta), _delta(g, i, i + delta))  # (n, 4, 4)
    tr = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = rotation_angle_deg(err)
    return RpeResult(
        delta=delta,
        num_pairs=n,
        trans_mean=float(tr.mean()),
        trans_rmse=float(np.sqrt(np.mean(tr**2))),
        rot_mean=float(rot.mean()),
        rot_rmse=float(np.sqrt(np.mean(rot**2))),
    )
