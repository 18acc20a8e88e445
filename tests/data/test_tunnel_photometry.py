"""The camera of the ``tunnel`` world as the network samples it: colours of a surface point in two
frames agree at the true motion, and how much of that survives the image pyramid's strides."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("embreex")

from dvlo4d.projection import project_to_image
from tests.helpers.tunnel_pairs import tunnel_chunk

SCALES = (0.0, 0.5, 1.0, 1.5, 2.0)


def _colours(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear colours (N, 3) of image (3, h, w) at pixels uv (N, 2) (pixel centres at integers)."""
    h, w = image.shape[-2:]
    grid = torch.stack([(uv[:, 0] + 0.5) / w * 2 - 1, (uv[:, 1] + 0.5) / h * 2 - 1], -1)
    return F.grid_sample(image[None], grid[None, None], align_corners=False)[0, :, 0].T


def _in_image(uv: torch.Tensor, depth: torch.Tensor, hw: tuple[float, float]) -> torch.Tensor:
    return (depth > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < hw[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < hw[0])


def test_the_camera_references_agree_in_colour_at_the_true_motion(tmp_path):
    """What SQF samples of a surface point in frames t and t+1 (the transform's images and
    lidar_to_image, as the network gets them) has the same colour when frame t+1's grid points are
    moved by the true motion, less when by a fraction or a multiple of it: the projection is right
    and the panels show the motion along the track. At half the image's resolution the minimum is
    still at the truth; at a quarter (the stride of the tiny network's finest image level),
    box-filtered, the dip is shallower than at a half (on these frames it is no dip: a coarse view
    of a tunnel hardly changes under forward motion, so standing still agrees best)."""
    batch = tunnel_chunk(tmp_path)
    errors = {}
    for stride in (1, 2, 4):
        per_scale = {s: [] for s in SCALES}
        size = batch.image_size[0, 0].double() / stride
        for t in range(batch.pairs):
            pose = batch.rel_poses[0, t]
            assert pose[0, 3] > 0.4  # the pairs used move along the track
            pts = batch.grids[0, t + 1].permute(1, 2, 0).reshape(-1, 3)
            pts = pts[(pts != 0).any(-1)]  # (N, 3) frame t+1
            before, after = (F.avg_pool2d(batch.images[0, i, 0][None], stride)[0] for i in (t, t + 1))
            to_image = batch.lidar_to_image[0, :, 0].clone()  # (T+1, 3, 4)
            to_image[:, :2] /= stride
            uv1, d1 = project_to_image(pts[None, None], to_image[t + 1][None])
            for s in SCALES:
                moved = pts @ pose[:3, :3].T + s * pose[:3, 3]  # into frame t
                uv0, d0 = project_to_image(moved[None, None], to_image[t][None])
                ok = _in_image(uv0[0, 0], d0[0, 0], size) & _in_image(uv1[0, 0], d1[0, 0], size)
                assert ok.sum() > 200
                diff = _colours(before, uv0[0, 0][ok]) - _colours(after, uv1[0, 0][ok])
                per_scale[s].append(float(diff.abs().mean()))
        errors[stride] = {s: float(np.mean(v)) for s, v in per_scale.items()}
    for stride in (1, 2):
        assert min(errors[stride], key=errors[stride].get) == 1.0, errors[stride]
    dip = {k: (e[0.5] + e[1.5]) / (2 * e[1.0]) - 1 for k, e in errors.items()}  # relative depth of the minimum
    assert dip[1] > dip[2] > dip[4] and dip[2] > 0.1, dip
