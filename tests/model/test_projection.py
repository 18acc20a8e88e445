"""Cylindrical projection: nearest point wins, deterministic, every row reachable."""

from __future__ import annotations

import math

import numpy as np
import torch

from dvlo4d.projection import cylindrical_pixels, project_to_grid, project_to_image


def test_forward_point_lands_in_middle_column_and_fov_limits_are_rows():
    H, W = 64, 1800
    pts = torch.tensor([[10.0, 0.0, 0.0]])
    row, col = cylindrical_pixels(pts, H, W)
    assert col.item() == W // 2
    for elev, expected_row in [(2.0, 0), (-24.8, H - 1)]:
        e = math.radians(elev)
        r, _ = cylindrical_pixels(torch.tensor([[math.cos(e), 0.0, math.sin(e)]], dtype=torch.float64), H, W)
        assert r.item() == expected_row


def test_all_rows_used_by_hdl64_like_beams():
    H, W = 64, 1800
    elev = np.radians(np.linspace(-24.8, 2.0, 64))
    az = np.radians(np.linspace(-180, 180, 360, endpoint=False))
    e, a = np.meshgrid(elev, az, indexing="ij")
    xyz = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(1, -1, 3) * 20
    grid, _ = project_to_grid(torch.from_numpy(xyz), H, W)
    occupied_rows = (grid.abs().sum(-1) > 0).any(-1)[0]
    assert bool(occupied_rows.all())


def test_nearest_point_wins_and_features_follow():
    pts = torch.tensor([[[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    feats = torch.tensor([[[1.0], [2.0], [3.0], [4.0]]], requires_grad=True)
    grid, f = project_to_grid(pts, 8, 36, features=feats)
    occ = grid.abs().sum(-1) > 0
    assert occ.sum() == 1
    assert torch.equal(grid[occ][0], torch.tensor([5.0, 0.0, 0.0]))
    assert f[occ].item() == 2.0
    f.sum().backward()
    assert torch.equal(feats.grad[0, :, 0], torch.tensor([0.0, 1.0, 0.0, 0.0]))


def test_deterministic_under_permutation_and_batched():
    rng = np.random.default_rng(0)
    xyz = torch.from_numpy(rng.normal(size=(2, 3000, 3)) * 15)
    g1, _ = project_to_grid(xyz, 16, 90)
    perm = torch.randperm(3000)
    g2, _ = project_to_grid(xyz[:, perm], 16, 90)
    assert torch.equal(g1, g2)
    single, _ = project_to_grid(xyz[1:], 16, 90)
    assert torch.equal(single[0], g1[1])
    # brute force: per pixel the minimum range
    row, col = cylindrical_pixels(xyz[0], 16, 90)
    r = xyz[0].norm(dim=-1)
    for i, j in [(row[k].item(), col[k].item()) for k in range(0, 3000, 97)]:
        sel = (row == i) & (col == j)
        assert torch.isclose(g1[0, i, j].norm(), r[sel].min())


def test_camera_projection():
    P = torch.tensor([[100.0, 0, 50, 0], [0, 100.0, 20, 0], [0, 0, 1, 0]])
    uv, depth = project_to_image(torch.tensor([[1.0, 2.0, 4.0]]), P)
    assert torch.allclose(uv, torch.tensor([[75.0, 70.0]])) and depth.item() == 4.0
