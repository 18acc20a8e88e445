"""Sparse Query Fusion: fusion mask, reference-point alignment, LiDAR-only points, Eq. 1 at init."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from dvlo4d.model.fusion import LevelFusion, SparseQueryFusion, camera_references
from tests.helpers.paths import KITTI_TR_04_10

# KITTI odometry image_2 projection of sequences 04-10 (calib.txt P2)
P2 = np.array(
    [
        [7.070912e02, 0.0, 6.018873e02, 4.688783e01],
        [0.0, 7.070912e02, 1.831104e02, 1.178601e-01],
        [0.0, 0.0, 1.0, 6.203223e-03],
    ]
)
L2I = torch.tensor(P2 @ KITTI_TR_04_10, dtype=torch.float32)  # (3, 4)


def _points(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = (torch.rand(1, n, 3, generator=g) - 0.5) * torch.tensor([200.0, 120.0, 6.0])
    xyz[0, :5] = 0.0  # empty pixels
    return xyz


def test_fusion_mask_matches_direct_projection():
    xyz = _points(4000, 0)
    valid = (xyz != 0).any(-1)
    size = torch.tensor([[[370, 1226]]])
    ref, in_view = camera_references(xyz, valid, L2I[None, None], size, (384, 1296), max_depth=70.4)
    # direct: P2 @ Tr @ [x, y, z, 1] in float64
    hom = np.concatenate([xyz[0].double().numpy(), np.ones((4000, 1))], 1)
    p = hom @ (P2 @ KITTI_TR_04_10).T
    depth = p[:, 2]
    u, v = p[:, 0] / depth, p[:, 1] / depth
    expected = (depth > 1e-5) & (depth <= 70.4) & (u >= 0) & (u < 1226) & (v >= 0) & (v < 370)
    expected &= valid[0].numpy()
    assert 100 < expected.sum() < 3900  # the scene has points on both sides of the mask
    # float32 vs float64 can only disagree within a hair of the image border
    disagree = in_view[0, 0].numpy() != expected
    near_edge = (np.abs(u) < 0.05) | (np.abs(u - 1226) < 0.05) | (np.abs(v) < 0.05) | (np.abs(v - 370) < 0.05)
    assert not (disagree & ~near_edge).any()
    ok = expected & ~near_edge
    assert np.allclose(ref[0, 0, ok, 0].numpy(), (u[ok] + 0.5) / 1296, atol=1e-5)
    assert np.allclose(ref[0, 0, ok, 1].numpy(), (v[ok] + 0.5) / 384, atol=1e-5)


def test_reference_point_samples_the_projected_pixel():
    """A point projecting onto pixel centre (u, v) samples exactly image[v, u] (align_corners=False)."""
    h, w = 6, 10
    image = torch.arange(h * w, dtype=torch.float32).reshape(1, 1, h, w)
    l2i = torch.tensor([[[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]]]])  # uv = (x, y) / z
    xyz = torch.tensor([[[3.0, 2.0, 1.0], [7.0, 5.0, 1.0], [0.0, 0.0, 1.0]]])
    ref, in_view = camera_references(
        xyz, torch.ones(1, 3, dtype=torch.bool), l2i, torch.tensor([[[h, w]]]), (h, w), 70.0
    )
    assert in_view.all()
    got = F.grid_sample(image, 2 * ref - 1, align_corners=False)[0, 0, 0]
    assert torch.allclose(got, torch.tensor([image[0, 0, 2, 3], image[0, 0, 5, 7], image[0, 0, 0, 0]]), atol=1e-4)


def test_initial_fusion_is_eq1_and_picks_only_cameras_that_see_the_point():
    """At initialisation the attention is Eq. 1 with uniform alpha; with constant image features
    per camera every sample equals that camera's projected feature, so the output is known."""
    torch.manual_seed(0)
    C, Ci, Nc = 8, 6, 2
    sqf = SparseQueryFusion(channels=C, image_channels=Ci, heads=2, points=3, cameras=Nc)
    feats = torch.randn(1, 4, C)
    xyz = torch.randn(1, 4, 3)
    const = torch.randn(Nc, Ci)
    image = const[None, :, :, None, None].expand(1, Nc, Ci, 9, 9).contiguous()
    ref = torch.full((1, Nc, 4, 2), 0.5)  # image centre: all samples stay inside
    in_view = torch.tensor([[[True, False, True, False], [False, True, True, False]]])
    out = sqf(feats, xyz, image, ref, in_view)
    W_kv, b_kv = sqf.key_value.weight[:, :, 0, 0], sqf.key_value.bias
    value = const @ W_kv[C:].T + b_kv[C:]  # (Nc, C) value of each camera
    expected = [value[0], value[1], 0.5 * (value[0] + value[1])]
    for i, v in enumerate(expected):
        assert torch.allclose(out[0, i], sqf.output_proj(v), atol=1e-5)
    assert torch.allclose(out[0, 3], sqf.output_proj.bias, atol=1e-6)  # no camera: nothing sampled


def test_points_outside_every_camera_stay_lidar_only_and_image_changes_the_others():
    torch.manual_seed(0)
    fusion = LevelFusion(
        local=SparseQueryFusion(channels=8, image_channels=4, heads=2, points=2, cameras=1), channels=8, max_depth=70.4
    )
    xyz = _points(64, 1).reshape(1, 8, 8, 3)
    feats = torch.randn(1, 8, 8, 8) * (xyz != 0).any(-1, keepdim=True)
    image = torch.randn(1, 1, 4, 12, 40)
    size = torch.tensor([[[370, 1226]]])
    out = fusion(feats, xyz, image, L2I[None, None], size, (384, 1296))
    _, in_view = camera_references(
        xyz.reshape(1, 64, 3), (xyz != 0).any(-1).reshape(1, 64), L2I[None, None], size, (384, 1296), 70.4
    )
    inside = in_view[0, 0].reshape(8, 8)
    assert inside.any() and (~inside).any()
    assert torch.equal(out[0][~inside], feats[0][~inside])
    assert not torch.allclose(out[0][inside], feats[0][inside])
