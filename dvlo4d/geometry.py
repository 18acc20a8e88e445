"""Rotations, rigid transforms and the KITTI frame conventions (docs/ARCHITECTURE.md, "Frames and conventions").

Every function accepts torch tensors *or* numpy arrays with any leading batch shape and returns
the same kind it was given (numpy in, numpy out; dtype preserved). The torch path is
differentiable; the network uses it for the warp-refinement of Section III-C.

Conventions:

* Quaternions are scalar-first ``(w, x, y, z)``; the canonical sign has ``w >= 0``.
* A pose is a 4x4 homogeneous matrix; ``T @ [p, 1]`` maps points of the child frame into the
  parent frame.
* For a frame pair ``(t-1, t)`` the target is ``T_rel = inv(P_{t-1}) @ P_t`` in the LiDAR frame: it
  maps points of frame ``t`` into frame ``t-1``.
* KITTI stores camera-0 poses ``C_t``; with ``Tr`` the 4x4 velodyne->cam0 matrix of the sequence,
  LiDAR poses are ``P_t = inv(Tr) @ C_t @ Tr`` and ``C_t = Tr @ P_t @ inv(Tr)``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", torch.Tensor, np.ndarray)

__all__ = [
    "quat_normalize",
    "quat_canonical",
    "quat_conjugate",
    "quat_inverse",
    "quat_multiply",
    "quat_rotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_angle",
    "qt_to_matrix",
    "matrix_to_qt",
    "qt_compose",
    "se3_compose",
    "se3_inverse",
    "transform_points",
    "rotation_angle",
    "relative_poses",
    "accumulate_poses",
    "cam_to_lidar",
    "lidar_to_cam",
    "kitti_relative_lidar_poses",
]


def _numpy_compatible(fn: Callable) -> Callable:
    """Let a torch implementation take numpy arrays: zero-copy in, numpy out."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(isinstance(a, np.ndarray) for a in (*args, *kwargs.values())):
            return fn(*args, **kwargs)

        def to_torch(a):
            return torch.from_numpy(np.ascontiguousarray(a)) if isinstance(a, np.ndarray) else a

        out = fn(*map(to_torch, args), **{k: to_torch(v) for k, v in kwargs.items()})
        if isinstance(out, tuple):
            return tuple(o.numpy() for o in out)
        return out.numpy()

    return wrapper


# ----------------------------------------------------------------------------- quaternions


@_numpy_compatible
def quat_normalize(q: Array, eps: float = 1e-10) -> Array:
    """Unit quaternion ``q / max(|q|, eps)`` (..., 4); ``eps`` guards the zero vector
    (EfficientLO-Net adds 1e-10 to the norm; a clamp keeps unit inputs exactly unit)."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


@_numpy_compatible
def quat_canonical(q: Array) -> Array:
    """The same rotation with ``w >= 0`` (..., 4). ``q`` and ``-q`` are one rotation."""
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    return q * sign


@_numpy_compatible
def quat_conjugate(q: Array) -> Array:
    """``(w, -x, -y, -z)`` (..., 4)."""
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


@_numpy_compatible
def quat_inverse(q: Array) -> Array:
    """``conj(q) / |q|^2`` (..., 4); equals the conjugate for unit quaternions."""
    return quat_conjugate(q) / (q * q).sum(dim=-1, keepdim=True)


@_numpy_compatible
def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product ``a (x) b`` (..., 4); broadcasts over leading dims."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


@_numpy_compatible
def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate vectors: ``q (x) [0, v] (x) q^-1`` (vector part), ``q`` (..., 4), ``v`` (..., 3).

    Written in the closed form ``v + 2w (u x v) + 2 u x (u x v)`` for a unit ``q = (w, u)``; a
    non-unit ``q`` is normalised first, which equals the paper's ``q [0, v] q^-1`` with the true
    inverse (Section III-C).
    """
    q = quat_normalize(q)
    w, u = q[..., :1], q[..., 1:]
    u, v = torch.broadcast_tensors(u, v)
    uv = torch.cross(u, v, dim=-1)
    return v + 2.0 * w * uv + 2.0 * torch.cross(u, uv, dim=-1)


@_numpy_compatible
def quat_to_matrix(q: Array) -> Array:
    """Rotation matrix (..., 3, 3) of a quaternion (..., 4) (normalised first)."""
    w, x, y, z = quat_normalize(q).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


@_numpy_compatible
def matrix_to_quat(R: Array) -> Array:
    """Canonical unit quaternion (..., 4), ``w >= 0``, of rotation matrices (..., 3, 3).

    Shepperd's method, vectorised: of the four candidate formulas the one with the largest
    denominator is taken per matrix, which keeps it accurate near 180 degrees.
    """
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # 4 * squares of (w, x, y, z), each from the diagonal
    cand = torch.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = cand.argmax(dim=-1, keepdim=True)  # (...,1)
    s = 2.0 * torch.sqrt(torch.clamp(cand.gather(-1, best), min=1e-30))  # 4 * |component|
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    s = s[..., 0]
    options = torch.stack(
        [
            torch.stack([s / 4, d21 / s, d02 / s, d10 / s], -1),  # w largest
            torch.stack([d21 / s, s / 4, s10 / s, s02 / s], -1),  # x largest
            torch.stack([d02 / s, s10 / s, s / 4, s21 / s], -1),  # y largest
            torch.stack([d10 / s, s02 / s, s21 / s, s / 4], -1),  # z largest
        ],
        dim=-2,
    )  # (..., 4 options, 4)
    q = options.gather(-2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    return quat_canonical(quat_normalize(q))


@_numpy_compatible
def quat_angle(q: Array) -> Array:
    """Rotation angle in radians (...,) of a quaternion (..., 4), in ``[0, pi]``."""
    q = quat_normalize(q)
    return 2.0 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


# ----------------------------------------------------------------------------- rigid transforms


@_numpy_compatible
def qt_to_matrix(q: Array, t: Array) -> Array:
    """4x4 homogeneous matrix (..., 4, 4) from a quaternion (..., 4) and a translation (..., 3)."""
    R = quat_to_matrix(q)
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


@_numpy_compatible
def matrix_to_qt(T: Array) -> tuple[Array, Array]:
    """(canonical quaternion (..., 4), translation (..., 3)) of a 4x4 matrix (..., 4, 4)."""
    return matrix_to_quat(T[..., :3, :3]), T[..., :3, 3].clone()


@_numpy_compatible
def qt_compose(dq: Array, dt: Array, q: Array, t: Array) -> tuple[Array, Array]:
    """Compose a residual ``(dq, dt)`` onto a coarser pose ``(q, t)`` (Section III-C).

    ``q^l = dq (x) q^{l+1}`` and ``[0, t^l] = dq [0, t^{l+1}] dq^-1 + [0, dt]``: the same as the
    matrix product ``[dq|dt] @ [q|t]``.
    """
    return quat_multiply(dq, q), quat_rotate(dq, t) + dt


@_numpy_compatible
def se3_compose(A: Array, B: Array) -> Array:
    """``A @ B`` for (..., 4, 4) transforms (broadcasting)."""
    return A @ B


@_numpy_compatible
def se3_inverse(T: Array) -> Array:
    """Rigid-body inverse ``[R^T | -R^T t]`` (..., 4, 4). For matrices that are only nearly
    orthonormal (KITTI's printed poses and Tr) use :func:`torch.linalg.inv` instead."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


@_numpy_compatible
def transform_points(T: Array, p: Array) -> Array:
    """Apply (..., 4, 4) transforms to points (..., N, 3): ``R p + t``."""
    return p @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


@_numpy_compatible
def rotation_angle(R: Array) -> Array:
    """Angle in radians (...,) of rotation matrices (..., 3, 3) (or the rotation block of 4x4),
    as the KITTI devkit: ``acos(clamp((trace - 1) / 2, -1, 1))``."""
    R = R[..., :3, :3]
    d = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return torch.acos(d.clamp(-1.0, 1.0))


# ----------------------------------------------------------------------------- trajectories


@_numpy_compatible
def relative_poses(P: Array) -> Array:
    """Relative poses ``inv(P_{t-1}) @ P_t`` (..., N-1, 4, 4) of a trajectory (..., N, 4, 4).

    Solved with a general linear solve, not ``R^T``: KITTI's printed matrices are orthonormal
    only to ~1e-7, and the exact inverse makes :func:`accumulate_poses` undo this to rounding.
    """
    return torch.linalg.solve(P[..., :-1, :, :], P[..., 1:, :, :])


@_numpy_compatible
def accumulate_poses(T_rel: Array, P0: Array | None = None) -> Array:
    """Trajectory (..., N+1, 4, 4) from relative poses (..., N, 4, 4): ``P_t = P_{t-1} @ T_rel_t``
    starting at ``P0`` (identity by default)."""
    n = T_rel.shape[-3]
    if P0 is None:
        P0 = torch.eye(4, dtype=T_rel.dtype, device=T_rel.device).expand(*T_rel.shape[:-3], 4, 4)
    poses = [P0]
    for i in range(n):
        poses.append(poses[-1] @ T_rel[..., i, :, :])
    return torch.stack(poses, dim=-3)


def _homogeneous(Tr: torch.Tensor) -> torch.Tensor:
    """A 3x4 extrinsic as 4x4 (a 4x4 is returned unchanged)."""
    if Tr.shape[-2:] == (4, 4):
        return Tr
    bottom = torch.zeros(*Tr.shape[:-2], 1, 4, dtype=Tr.dtype, device=Tr.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([Tr, bottom], dim=-2)


@_numpy_compatible
def cam_to_lidar(C: Array, Tr: Array) -> Array:
    """KITTI camera-0 poses (..., 4, 4) to LiDAR-frame poses: ``inv(Tr) @ C @ Tr``.

    ``Tr`` is the velodyne->cam0 matrix of calib.txt, (3, 4) or (4, 4)."""
    Tr = _homogeneous(Tr).to(C.dtype)
    return torch.linalg.solve(Tr, C @ Tr)


@_numpy_compatible
def lidar_to_cam(P: Array, Tr: Array) -> Array:
    """LiDAR-frame poses (..., 4, 4) to KITTI camera-0 poses: ``Tr @ P @ inv(Tr)``."""
    Tr = _homogeneous(Tr).to(P.dtype)
    # Tr @ P @ inv(Tr) == (inv(Tr)^T @ (Tr @ P)^T)^T, solved without forming inv(Tr)
    return torch.linalg.solve(Tr.transpose(-1, -2), (Tr @ P).transpose(-1, -2)).transpose(-1, -2)


@_numpy_compatible
def kitti_relative_lidar_poses(C: Array, Tr: Array) -> Array:
    """Training targets (N-1, 4, 4) from KITTI camera poses (N, 4, 4):
    ``T_rel = inv(Tr) @ inv(C_{t-1}) @ C_t @ Tr`` (docs/ARCHITECTURE.md, "Frames and conventions")."""
    return cam_to_lidar(relative_poses(C), Tr)
