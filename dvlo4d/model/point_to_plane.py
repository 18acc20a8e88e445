"""Point-to-plane pose step of the refinement levels (``model.pose_solver: point_to_plane``; the
paper and EfficientLO-Net regress ``(dq, dt)`` with an FC head, Section III-C).

Why not point-to-point onto soft matches (:mod:`dvlo4d.model.pose_solver`): the frame-2 samples
near a warped frame-1 point lie on the LiDAR rings of frame 2, which sample a surface at the
sensor's own angles. A mean of nearby samples is pulled along the surface toward that pattern,
so point-to-point steps settle on a biased pose (hundredths to tenths of a degree of yaw on a
straight pair; tests/model/test_model_point_to_plane.py measures both steps on kitti-preset pairs). The distance of a point to the *plane* through its match does not
change when the match slides along the surface, which removes that bias: point-to-plane ICP
(Chen & Medioni, "Object modelling by registration of multiple range images", 1992), linearised
as in K.-L. Low, "Linear least-squares optimization for point-to-plane ICP surface
registration" (TR04-004, UNC 2004), with projective data association on the range image
(KinectFusion's) and a Geman-McClure kernel with its scale tied to the matching gate (KISS-ICP,
PRBonn/kiss-icp, ``Registration.cpp``). The learned confidences weigh the points, as DeepVCP's
and DMLO's learned weights do.

Per refinement level, ``iterations`` times (each on matches found again, like ICP):

* match: every warped frame-1 point ``p_i`` looks in a window of frame 2's *input* grid around
  its own cylindrical pixel and takes the nearest point ``y_i`` within ``gate`` metres; its
  normal ``n_i`` comes from a PCA of the frame-2 points around ``y_i`` (:func:`normals_at`, no
  parameters; a point whose match has no plane is not used);
* residual ``r_i = n_i . (y_i - p_i)``; robust weight ``k^2 / (k^2 + r_i^2)^2`` (Geman-McClure)
  times the learned confidence ``c_i = softmax_i(FC([E'_i, M_i]))``, renormalised to sum to 1.
  The kernel scale ``k`` anneals from ``gate`` at the first step to ``gate / 3`` at the last
  (KISS-ICP: gate 3 sigma, kernel sigma): a wide kernel lets the first step move far, the narrow
  one keeps the last from being pulled by points off the surface (from 1 deg and 0.3 m off, the
  fixed kernel ``gate / 3`` left 0.02-0.03 deg after 3 steps where the annealed one leaves < 0.015);
* the damped Gauss-Newton step around the identity:

      minimise  sum_i w_i (n_i . (p_i + w x p_i + dt - y_i))^2 + lambda |(w, dt)|^2
      a_i = [p_i x n_i, n_i] (6,),  (sum_i w_i a_i a_i^T + lambda I) (w, dt) = sum_i w_i a_i r_i

  and ``dq = exp(w / 2)``, composed onto the steps before.

A scan with no usable match (no normals, nothing within the gate) gives the zero step, so the
level keeps the coarser pose; directions no plane constrains (a single flat ground, the motion
along a tunnel) stay where the damping holds them: at zero, or with ``model.solver_prior: head``
at the residual of the level's pose head (the paper's FC head on the pooled embedding): the
damping term becomes ``lambda |(w, dt) - x_head|^2``, a Gaussian prior of the learned residual,
so the planes set the directions they constrain (their information ``>> lambda``) and the head,
whose embedding carries the fused image features, sets the others. Nothing here is NaN for any input.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from dvlo4d.geometry import quat_rotate
from dvlo4d.model.grouping import valid_points, window_offsets
from dvlo4d.model.layers import masked_softmax
from dvlo4d.model.pose_solver import axis_angle_to_quat
from dvlo4d.model.precision import compose_pose, float32_region
from dvlo4d.projection import cylindrical_pixels

# more normal equations of the pose so far (dq, dt) of a level's steps: (H (B, 6, 6), g (B, 6), the
# plane-information threshold below which they enter; the camera's photometric terms)
ExtraTerms = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, float]]

MIN_NORMAL_POINTS = 4  # a plane fit needs at least this many neighbours (itself included)
MIN_SPREAD_RATIO = 1e-2  # middle / largest eigenvalue below this: the points lie on a line (one ring)


@torch.no_grad()
@float32_region
def _fit_normals(
    xyz: torch.Tensor, pixels: torch.Tensor, window: tuple[int, int] | list[int], radius: float
) -> torch.Tensor:
    """Unit normals (K, 3) of a cylindrical grid xyz (B, H, W, 3) at the pixels ``pixels`` (K,),
    indices into the grid flattened over batch, rows and columns (see :func:`normals_at`)."""
    B, H, W, _ = xyz.shape
    dh, dw = window_offsets(window, xyz.device)  # (P,)
    pts = xyz.reshape(B * H * W, 3)
    image, pixel = pixels // (H * W), pixels % (H * W)  # (K,)
    row, col = pixel // W, pixel % W
    rows = row[:, None] + dh  # (K, P)
    flat = image[:, None] * (H * W) + rows.clamp(0, H - 1) * W + (col[:, None] + dw) % W  # (K, P)
    nb = pts[flat]  # (K, P, 3)
    centre = pts[pixels]  # (K, 3)
    d = nb - centre[:, None]  # offsets from the pixel's point
    ok = (rows >= 0) & (rows < H) & valid_points(nb) & (d.square().sum(-1) <= radius * radius)  # (K, P)
    ok = ok & valid_points(centre)[:, None]
    d = d * ok[..., None]
    count = ok.sum(-1).to(xyz.dtype)[:, None, None].clamp_min(1)  # (K, 1, 1)
    m = d.sum(1)[..., None] / count  # (K, 3, 1) mean offset
    cov = torch.einsum("kpi,kpj->kij", d, d) / count - m @ m.transpose(-1, -2)  # (K, 3, 3)
    cov = cov.double() + 1e-12 * torch.eye(3, dtype=torch.float64, device=cov.device)  # a 0 matrix stays solvable
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    normal = evecs[..., 0].to(xyz.dtype)  # (K, 3)
    good = (count[:, 0, 0] >= MIN_NORMAL_POINTS) & (evals[..., 1] > MIN_SPREAD_RATIO * evals[..., 2])
    facing = torch.where((normal * centre).sum(-1, keepdim=True) > 0, -normal, normal)  # n . p <= 0
    return torch.where(good[:, None], facing, torch.zeros_like(facing))


def _batch_pixels(index: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Pixel indices (B, M) into each image's flattened grid -> (B * M,) into the batch's."""
    offset = torch.arange(index.shape[0], device=index.device)[:, None] * (H * W)
    return (index + offset).reshape(-1)


def normals_at(
    xyz: torch.Tensor, index: torch.Tensor, window: tuple[int, int] | list[int], radius: float
) -> torch.Tensor:
    """Unit normals (B, M, 3) of a cylindrical grid xyz (B, H, W, 3) at the pixels ``index``
    (B, M) (flattened): the eigenvector of the smallest eigenvalue of the covariance of the valid
    points of the pixel's window (columns wrap) within ``radius`` metres of it, turned toward the
    sensor. Zeros where the pixel is empty, has fewer than :data:`MIN_NORMAL_POINTS` such points,
    or they lie on a line. Only the matched pixels are fitted (a pair matches ~14k of the paper
    grid's 115k pixels), so no normal map of the whole frame is made."""
    B, H, W, _ = xyz.shape
    return _fit_normals(xyz, _batch_pixels(index, H, W), window, radius).reshape(*index.shape, 3)


class PlaneTarget:
    """Frame 2 as the point-to-plane step sees it: its input grid ``xyz`` (B, H, W, 3) (zeros =
    empty) and the grid's vertical FOV ``fov`` (up, down) in degrees. It keeps the normals it
    fitted: a pixel's normal depends only on the grid, the window and the radius, so the steps of
    all refinement levels of one pair (3 levels x ``solver_iterations``, matching mostly the same
    pixels again) fit each matched pixel once (:meth:`normals`)."""

    def __init__(self, xyz: torch.Tensor, fov: tuple[float, float]) -> None:
        self.xyz, self.fov = xyz, fov
        self._fit: tuple[tuple[int, ...], float] | None = None  # the (window, radius) of the kept normals
        self._normals: torch.Tensor | None = None  # (B * H * W, 3), zeros where not fitted yet
        self._known: torch.Tensor | None = None  # (B * H * W,) bool: fitted
        self._far: dict[int, torch.Tensor] = {}  # far_channels per padding

    def far_channels(self, pad: int) -> torch.Tensor:
        """The grid channel first with ``pad`` rows above and below, flattened: (B, 3, (H + 2 pad) W);
        empty pixels and padding rows +inf (kept per ``pad``)."""
        if pad not in self._far:
            far = torch.where(valid_points(self.xyz).unsqueeze(-1), self.xyz, torch.full_like(self.xyz, torch.inf))
            far = torch.nn.functional.pad(far.permute(0, 3, 1, 2), (0, 0, pad, pad), value=torch.inf)
            self._far[pad] = far.reshape(far.shape[0], 3, -1)
        return self._far[pad]

    def normals(self, index: torch.Tensor, window: tuple[int, int] | list[int], radius: float) -> torch.Tensor:
        """:func:`normals_at` the pixels ``index`` (B, M), each pixel fitted once per target."""
        B, H, W, _ = self.xyz.shape
        fit = (tuple(window), float(radius))
        if self._fit != fit or self._normals is None or self._known is None:
            self._fit = fit
            self._normals = self.xyz.new_zeros(B * H * W, 3)
            self._known = torch.zeros(B * H * W, dtype=torch.bool, device=self.xyz.device)
        pixels = _batch_pixels(index, H, W)  # (B * M,)
        new = torch.unique(pixels[~self._known[pixels]])
        if new.numel():
            self._normals[new] = _fit_normals(self.xyz, new, window, radius).to(self._normals.dtype)
            self._known[new] = True
        return self._normals[pixels].reshape(B, -1, 3)


def grid_normals(xyz: torch.Tensor, window: tuple[int, int] | list[int], radius: float) -> torch.Tensor:
    """:func:`normals_at` every pixel: (B, H, W, 3) normals of a grid (B, H, W, 3) (for plots
    and checks; the pose step fits only its matches)."""
    B, H, W, _ = xyz.shape
    index = torch.arange(H * W, device=xyz.device).expand(B, -1)
    return normals_at(xyz, index, window, radius).reshape(B, H, W, 3)


@torch.no_grad()
def projective_match(
    points: torch.Tensor, target: PlaneTarget, window: tuple[int, int] | list[int], gate: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest frame-2 point in a window of the input grid around each point's own
    cylindrical pixel (projective association): points (B, N, 3) -> index (B, N) into the
    flattened grid and found (B, N) bool (a point within ``gate`` metres; empty points find none)."""
    B, N, _ = points.shape
    H, W = target.xyz.shape[1:3]
    row, col = cylindrical_pixels(points, H, W, target.fov[0], target.fov[1])  # (B, N)
    dh, dw = window_offsets(window, points.device)  # (P,)
    pad = int(dh.abs().max())
    rows = row[..., None] + dh  # (B, N, P)
    cols = (col[..., None] + dw) % W
    # the candidates read from the +inf-padded grid, channel by channel: rows off the grid and
    # empty pixels are +inf, so they never pass the gate (no (B, N, P, 3) gather, no validity pass)
    at = (rows.clamp(-pad, H - 1 + pad) + pad) * W + cols  # (B, N, P) into the padded grid
    grid = target.far_channels(pad)  # (B, 3, (H + 2 pad) W)
    d2 = None
    for c in range(3):
        d = grid[:, c].gather(1, at.reshape(B, -1)).reshape(B, N, -1) - points[:, :, c, None]  # (B, N, P)
        d2 = d * d if d2 is None else d2.add_(d * d)
    ok = (d2 <= gate * gate) & valid_points(points)[..., None]  # (B, N, P)
    best = d2.masked_fill_(~ok, torch.inf).argmin(-1, keepdim=True)  # (B, N, 1)
    flat = rows.gather(-1, best).clamp(0, H - 1) * W + cols.gather(-1, best)
    return flat[..., 0], ok.any(-1)


def geman_mcclure(residual: torch.Tensor, kernel: float) -> torch.Tensor:
    """IRLS weight ``k^2 / (k^2 + r^2)^2`` (scaled to 1 at r = 0) of the Geman-McClure kernel, as
    KISS-ICP weighs its residuals (PRBonn/kiss-icp)."""
    k2 = kernel * kernel
    return (k2 / (k2 + residual.square())).square()


@float32_region
def weighted_point_to_plane(
    p: torch.Tensor,
    y: torch.Tensor,
    n: torch.Tensor,
    weights: torch.Tensor,
    damping: float,
    toward: torch.Tensor | None = None,
    extra: tuple[torch.Tensor, torch.Tensor, float] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The damped Gauss-Newton step ``(dq, dt)`` (B, 4), (B, 3) moving points p (B, N, 3) onto
    the planes through y (B, N, 3) with normals n (B, N, 3), under weights (B, N) (summing to 1,
    zeros where a point is not used): Low's linearisation ``a_i = [p_i x n_i, n_i]``. The damping
    pulls the step toward ``toward`` (B, 6) = (w, dt) (the prior's step, ``model.solver_prior:
    head``) instead of zero: ``(H + lambda I) x = g + lambda toward``. ``extra`` ((B, 6, 6), (B, 6),
    threshold): more normal equations in the same tangent space (the camera's photometric terms),
    added only in the directions the planes leave weak (:func:`weak_directions`)."""
    a = torch.cat([torch.linalg.cross(p, n, dim=-1), n], -1)  # (B, N, 6)
    r = (n * (y - p)).sum(-1)  # (B, N)
    wa = a * weights[..., None]
    info = torch.einsum("bni,bnj->bij", wa, a)  # (B, 6, 6) the planes' information
    H = info + damping * torch.eye(6, dtype=p.dtype, device=p.device)
    g = torch.einsum("bni,bn->bi", wa, r)  # (B, 6)
    if extra is not None:
        weak = weak_directions(info.detach(), extra[2])
        H = H + (weak @ extra[0].to(H.dtype) @ weak)
        g = g + (weak @ extra[1].to(g.dtype)[..., None])[..., 0]
    if toward is not None:
        g = g + damping * toward.to(g.dtype)
    x = torch.linalg.solve(H, g)  # (B, 6)
    return axis_angle_to_quat(x[:, :3]), x[:, 3:]


def weak_directions(H: torch.Tensor, threshold: float) -> torch.Tensor:
    """The projector (B, 6, 6) onto the eigenvectors of the planes' information H (B, 6, 6) whose
    eigenvalue is below ``threshold``: the directions the planes leave to the damping (the motion
    along a tunnel's walls). Other terms enter only there, so they cannot bias what the planes
    determine (degeneracy-aware fusion: Zhang, Kaess & Singh, "On degeneracy of optimization-based
    state estimation problems", ICRA 2016). Computed without gradients (an eigenvector's derivative
    diverges where eigenvalues meet)."""
    with torch.no_grad():
        evals, evecs = torch.linalg.eigh(H.double())  # ascending
        keep = (evals < threshold).to(evecs.dtype)  # (B, 6)
        return ((evecs * keep[:, None]) @ evecs.transpose(-1, -2)).to(H.dtype)


def tangent(dq: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """(w, dt) (B, 6) of a residual pose dq (B, 4) unit, dt (B, 3), to first order in the angle
    (``w = 2 vec(dq)``, the sign of dq fixed by its real part: a residual turns < 1 deg, where
    the first order is within 1e-5 of the rotation vector)."""
    sign = torch.where(dq[:, :1] < 0, -1.0, 1.0).to(dq.dtype)
    return torch.cat([2.0 * sign * dq[:, 1:], dt], -1)


def register_to_planes(
    p: torch.Tensor,
    confidence: torch.Tensor,
    target: PlaneTarget,
    *,
    window: tuple[int, int] | list[int],
    normal_window: tuple[int, int] | list[int],
    gate: float,
    damping: float,
    iterations: int,
    prior: tuple[torch.Tensor, torch.Tensor] | None = None,
    extra_terms: ExtraTerms | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``iterations`` re-matched point-to-plane steps (module docstring) of points p (B, N, 3)
    with confidences (B, N) (>= 0, zeros where a point is not used), composed -> (dq, dt). A
    match's plane is fitted to the frame-2 points of ``normal_window`` within ``gate`` of it.
    ``prior`` (dq, dt): the residual pose the damping pulls the steps toward (zero without it):
    each step's damping term is ``lambda |x_so_far + step - x_prior|^2`` in the tangent space.
    ``extra_terms(dq, dt)``: more normal equations of the step so far (the camera's photometric
    terms, :mod:`dvlo4d.model.photometric`), added where the planes leave a direction weak."""
    B = p.shape[0]
    dq = p.new_zeros(B, 4)
    dq[:, 0] = 1.0
    dt = p.new_zeros(B, 3)
    flat_xyz = target.xyz.reshape(B, -1, 3)
    for step in range(iterations):
        moved = quat_rotate(dq[:, None], p) + dt[:, None]  # (B, N, 3)
        moved = torch.where(valid_points(p)[..., None], moved, torch.zeros_like(moved))
        index, found = projective_match(moved.detach(), target, window, gate)
        y = flat_xyz.gather(1, index[..., None].expand(-1, -1, 3))  # (B, N, 3)
        n = target.normals(index, normal_window, gate)  # (B, N, 3), zeros: no plane
        found = found & valid_points(n)
        r = (n * (y - moved)).sum(-1).detach()
        w = confidence * geman_mcclure(r, gate / 3.0 ** (step / max(iterations - 1, 1))) * found
        w = w / w.sum(1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)  # all zero: the zero step
        toward = None if prior is None else tangent(*prior) - tangent(dq, dt)  # (B, 6)
        extra = None if extra_terms is None else extra_terms(dq.detach(), dt.detach())
        step_q, step_t = weighted_point_to_plane(moved, y, n, w, damping, toward, extra)
        dq, dt = compose_pose(step_q, step_t, dq, dt)
    return dq, dt


class PointToPlanePoseSolver(nn.Module):
    """The residual pose of a refinement level: re-matched point-to-plane steps onto frame 2's
    input grid, the points weighed by learned confidences (module docstring)."""

    def __init__(
        self,
        *,
        dim: int,
        damping: float,
        iterations: int,
        gate: float,
        window: tuple[int, int] | list[int],
        normal_window: tuple[int, int] | list[int],
        photometric_stride: int = 1,
    ) -> None:
        super().__init__()
        self.damping, self.iterations, self.gate = damping, iterations, gate
        self.photometric_stride = photometric_stride  # the box filter of this level's photometric terms
        self.window, self.normal_window = tuple(window), tuple(normal_window)
        self.confidence = nn.Linear(2 * dim, 1)

    def forward(
        self,
        xyz: torch.Tensor,
        valid: torch.Tensor,
        embedding: torch.Tensor,
        mask: torch.Tensor,
        target: PlaneTarget,
        prior: tuple[torch.Tensor, torch.Tensor] | None = None,
        extra_terms: ExtraTerms | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3) warped frame-1 points, valid (B, N) bool, embedding/mask (B, N, D) the
        level's ``E'`` and ``M`` -> residual (dq (B, 4), dt (B, 3)); ``prior``: the level's pose
        head's residual, which the damping pulls toward (``model.solver_prior: head``);
        ``extra_terms``: more normal equations of each step (:func:`register_to_planes`)."""
        logits = self.confidence(torch.cat([embedding, mask], -1)).squeeze(-1)  # (B, N)
        confidence = masked_softmax(logits, valid, dim=1)
        return register_to_planes(
            xyz,
            confidence,
            target,
            window=self.window,
            normal_window=self.normal_window,
            gate=self.gate,
            damping=self.damping,
            iterations=self.iterations,
            prior=prior,
            extra_terms=extra_terms,
        )
