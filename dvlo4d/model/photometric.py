"""Photometric Gauss-Newton terms of the camera for the point-to-plane levels
(``model.photometric_weight > 0``) [ours; the paper fuses the image only through SQF].

Where the LiDAR's planes leave a direction unconstrained (the motion along a tunnel's smooth
walls), the point-to-plane step holds it at its prior, and a learned fusion has to *learn* to
measure it. A camera measures it directly: a surface point keeps its colour from one frame to the
next, so the current frame's points, coloured in the current image and moved by the right motion,
find the same colours in the previous image. Direct visual-LiDAR alignment does this with LiDAR
depth (DVL-SLAM: Shin, Park & Kim, "Direct visual SLAM using sparse depth for camera-LiDAR
system", ICRA 2018; the photometric error of LSD-SLAM and DSO). Per refinement level and
Gauss-Newton step, with the points ``p_i`` of the current frame's input grid that a camera sees:

* the template colour ``c_i = I_cur(pi_cur(p_i))`` (bilinear, per channel), once per pair and stride;
* the residual ``e_i = I_prev(pi_prev(p'_i)) - c_i`` at the point moved by the pose so far,
  ``p'_i = q p_i q^-1 + t``, in the previous image box-filtered by the level's stride
  (``model.photometric_strides``: coarse to fine over the levels, a wider basin first);
* ``J_i = (dI/du du/dp + dI/dv dv/dp) [-[p'_i]_x | I_3]`` (per channel, (3, 6)), the image
  gradient by central differences, the projection's Jacobian from ``lidar_to_image``;
* Geman-McClure weights ``rho_i`` of ``|e_i|`` (scale ``model.photometric_kernel``, normalised
  image units), renormalised to sum to 1 over the points seen in both images;

and adds ``beta sum_i rho_i J_i^T J_i`` to the point-to-plane normal matrix and
``-beta sum_i rho_i J_i^T e_i`` to its right-hand side (``beta = model.photometric_weight``), both
projected onto the directions whose plane information is below ``model.photometric_threshold``
(:func:`~dvlo4d.model.point_to_plane.weak_directions`): the planes keep the directions they fix,
the camera sets those they leave to the damping. The images are the ones the network encodes,
so the diagnosis's ``image_noise`` replaces them here too. A pair that no camera sees adds nothing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dvlo4d.geometry import quat_rotate
from dvlo4d.model.grouping import valid_points
from dvlo4d.model.point_to_plane import ExtraTerms, geman_mcclure
from dvlo4d.model.precision import compose_pose, float32_region
from dvlo4d.projection import project_to_image

MIN_DEPTH = 1.0  # m along the optical axis: nearer points are not used (the camera's near field)


def _pooled(image: torch.Tensor, stride: int) -> torch.Tensor:
    """images (B, N_c, 3, h, w) box-filtered by ``stride`` -> (B, N_c, 3, h / s, w / s)."""
    if stride == 1:
        return image
    return F.avg_pool2d(image.flatten(0, 1), stride, ceil_mode=True).unflatten(0, image.shape[:2])


def _gradients(image: torch.Tensor) -> torch.Tensor:
    """Central differences (B, N_c, 3, 2, h, w) (d/du, d/dv per pixel) of images (B, N_c, 3, h, w)."""
    pad = F.pad(image.flatten(0, 2)[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]  # (B Nc 3, h + 2, w + 2)
    du = 0.5 * (pad[:, 1:-1, 2:] - pad[:, 1:-1, :-2])
    dv = 0.5 * (pad[:, 2:, 1:-1] - pad[:, :-2, 1:-1])
    return torch.stack([du, dv], 1).unflatten(0, image.shape[:3])


def _sample(image: torch.Tensor, uv: torch.Tensor, padded_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples (B, N_c, N, C) of images (B, N_c, C, h', w') (any stride of the padded
    (h, w) images) at full-resolution pixels uv (B, N_c, N, 2) (pixel centres at integers)."""
    h, w = padded_hw
    grid = torch.stack([(uv[..., 0] + 0.5) / w * 2 - 1, (uv[..., 1] + 0.5) / h * 2 - 1], -1)  # (B, Nc, N, 2)
    B, Nc = image.shape[:2]
    out = F.grid_sample(image.flatten(0, 1), grid.flatten(0, 1)[:, None], mode="bilinear", align_corners=False)
    return out[:, :, 0].transpose(1, 2).unflatten(0, (B, Nc))  # (B, Nc, N, C)


def _in_view(uv: torch.Tensor, depth: torch.Tensor, image_size: torch.Tensor) -> torch.Tensor:
    """(B, N_c, N) bool: in front of the camera beyond :data:`MIN_DEPTH` and inside the valid area
    ``image_size`` (B, N_c, 2) (rows, cols)."""
    size = image_size.to(uv.dtype)[:, :, None]  # (B, Nc, 1, 2)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= size[..., 1] - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= size[..., 0] - 1)
    return inside & (depth > MIN_DEPTH)


class PhotometricTarget:
    """The camera's side of one pair: the current frame's input points (B, M, 3) (zeros: empty),
    the current and previous frames' normalised images (B, N_c, 3, h, w) and projections
    ``lidar_to_image`` (B, N_c, 3, 4), the valid image area (B, N_c, 2), the weight
    ``beta``, the kernel scale and the plane-information threshold of the directions the terms
    enter. Pooled images, gradients and templates are kept per stride: the steps of a level
    (``solver_iterations``) share them."""

    def __init__(
        self,
        points: torch.Tensor,
        current: tuple[torch.Tensor, torch.Tensor],
        previous: tuple[torch.Tensor, torch.Tensor],
        image_size: torch.Tensor,
        *,
        weight: float,
        kernel: float,
        threshold: float,
    ) -> None:
        self.current, self.previous, self.image_size = current, previous, image_size
        self.points, self.uv, self.seen = self._seen_points(points.detach())
        self.padded_hw = tuple(current[0].shape[-2:])
        self.weight, self.kernel, self.threshold = weight, kernel, threshold
        self._kept: dict[int, tuple[torch.Tensor, ...]] = {}

    def _seen_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The points (B, M, 3) some camera sees, packed to the front: (B, K, 3) with K the most
        any frame has (a camera sees ~1/9 of a 360 deg scan: the steps run on K), their pixels in
        the current images (B, N_c, K, 2) and whether each camera sees them (B, N_c, K)."""
        uv, depth = project_to_image(points[:, None], self.current[1])  # (B, Nc, M, 2), (B, Nc, M)
        in_view = _in_view(uv, depth, self.image_size) & valid_points(points)[:, None]  # (B, Nc, M)
        seen = in_view.any(1).to(torch.uint8)  # (B, M)
        order = seen.argsort(dim=1, descending=True, stable=True)[:, : max(int(seen.sum(1).max()), 1)]  # (B, K)
        packed = points.gather(1, order[..., None].expand(-1, -1, 3))
        Nc = uv.shape[1]
        at = order[:, None].expand(-1, Nc, -1)  # (B, Nc, K)
        return packed, uv.gather(2, at[..., None].expand(-1, -1, -1, 2)), in_view.gather(2, at)

    def _at_stride(self, stride: int) -> tuple[torch.Tensor, ...]:
        """(template colours (B, Nc, M, 3), seen (B, Nc, M), previous image and its gradients) at ``stride``."""
        if stride not in self._kept:
            template = _sample(_pooled(self.current[0], stride), self.uv, self.padded_hw)
            prev = _pooled(self.previous[0], stride)
            self._kept[stride] = (template, self.seen, prev, _gradients(prev).flatten(2, 3))
        return self._kept[stride]

    def terms_for_level(self, warped_with: tuple[torch.Tensor, torch.Tensor], stride: int) -> ExtraTerms:
        """The photometric terms of a level's steps (``extra_terms`` of
        :func:`~dvlo4d.model.point_to_plane.register_to_planes`): its steps ``(dq, dt)`` compose onto
        ``warped_with`` (q (B, 4), t (B, 3)), the pose the level's points were warped with."""
        q0, t0 = (x.detach() for x in warped_with)

        def terms(dq: torch.Tensor, dt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
            return (*self.normal_equations(*compose_pose(dq, dt, q0, t0), stride), self.threshold)

        return terms

    @torch.no_grad()
    @float32_region
    def normal_equations(self, q: torch.Tensor, t: torch.Tensor, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(beta sum rho J^T J, -beta sum rho J^T e)``: (B, 6, 6), (B, 6) of the points moved by
        the pose (q (B, 4), t (B, 3)) into the previous frame, linearised in that frame's tangent
        space ``(w, dt)`` as the point-to-plane step is (module docstring)."""
        template, seen, prev, grads = self._at_stride(stride)
        moved = quat_rotate(q[:, None], self.points) + t[:, None]  # (B, M, 3)
        to_image = self.previous[1]  # (B, Nc, 3, 4)
        uv, depth = project_to_image(moved[:, None], to_image)  # (B, Nc, M, 2), (B, Nc, M)
        ok = seen & _in_view(uv, depth, self.image_size)  # (B, Nc, M)
        e = _sample(prev, uv, self.padded_hw) - template  # (B, Nc, M, 3)
        g = _sample(grads, uv, self.padded_hw).unflatten(-1, (3, 2)) / stride  # (B, Nc, M, 3, 2) per full-res pixel
        P, z = to_image[:, :, None], depth.clamp_min(1e-5)[..., None]  # (B, Nc, 1, 3, 4), (B, Nc, M, 1)
        duv_dp = (P[..., :2, :3] - uv[..., :, None] * P[..., 2:3, :3]) / z[..., None]  # (B, Nc, M, 2, 3)
        # d(u, v)/d(w, dt) of a left step p -> p + w x p + dt: rows [p x a, a] for a = du/dp, dv/dp
        # (a . (w x p) = w . (p x a)), as the point-to-plane rows [p x n, n]
        p = moved[:, None, :, None].expand_as(duv_dp)  # (B, Nc, M, 2, 3)
        duv_dx = torch.cat([torch.linalg.cross(p, duv_dp, dim=-1), duv_dp], -1)  # (B, Nc, M, 2, 6)
        J = g[..., 0:1] * duv_dx[..., 0:1, :] + g[..., 1:2] * duv_dx[..., 1:2, :]  # (B, Nc, M, 3, 6)
        rho = geman_mcclure(e.norm(dim=-1), self.kernel) * ok  # (B, Nc, M)
        rho = rho / rho.sum((1, 2), keepdim=True).clamp_min(torch.finfo(rho.dtype).tiny)
        rho = rho * self.weight
        B = J.shape[0]
        J, e = J.reshape(B, -1, 6), e.reshape(B, -1, 1)  # rows over (camera, point, channel)
        wJ = J * rho[..., None].expand(-1, -1, -1, 3).reshape(B, -1, 1)
        return wJ.transpose(1, 2) @ J, -(wJ.transpose(1, 2) @ e)[..., 0]  # (B, 6, 6), (B, 6)
