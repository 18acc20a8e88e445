"""The Table VII local fusers (model.fusion attention / cnn / clustering) against direct computations."""

from __future__ import annotations

import math

import torch

from dvlo4d.model.local_fusion import ClusterFusion, PointSamplingFusion, WindowAttentionFusion


def _pixel_ref(rows: list[int], cols: list[int], h: int, w: int) -> torch.Tensor:
    """(1, 1, N, 2) normalised references exactly at the centres of the given feature pixels."""
    x = (torch.tensor(cols, dtype=torch.float32) + 0.5) / w
    y = (torch.tensor(rows, dtype=torch.float32) + 0.5) / h
    return torch.stack([x, y], -1)[None, None]


def test_cluster_fusion_matches_a_loop_over_regions_and_pixels():
    torch.manual_seed(0)
    C, Ci, h, w, region = 4, 3, 4, 6, (2, 3)
    fuser = ClusterFusion(channels=C, image_channels=Ci, region=list(region), cameras=1)
    with torch.no_grad():
        fuser.alpha.fill_(2.0)
        fuser.beta.fill_(-0.5)
    rows, cols = [0, 1, 0, 3, 2, 3], [0, 2, 4, 1, 5, 5]  # regions 0, 0, 1, 2, 3, 3
    N = len(rows)
    ref = _pixel_ref(rows, cols, h, w)
    in_view = torch.tensor([[[True, True, True, True, True, False]]])
    image = torch.randn(1, 1, Ci, h, w)
    feats = torch.randn(1, N, C)
    out = fuser(feats, torch.zeros(1, N, 3), image, ref, in_view)

    with torch.no_grad():
        x_f = fuser.similarity_proj(image[0])[0]  # (C, h, w)
        x_v = fuser.value_proj(image[0])[0]
        reg = [(r // region[0]) * 2 + c // region[1] for r, c in zip(rows, cols)]
        s = {}
        for i in range(N):
            if not in_view[0, 0, i]:
                continue
            for y in range(h):
                for x in range(w):
                    if (y // region[0]) * 2 + x // region[1] == reg[i]:
                        cos = torch.nn.functional.cosine_similarity(x_f[:, rows[i], cols[i]], x_f[:, y, x], dim=0)
                        s[i, y, x] = torch.sigmoid(fuser.beta + fuser.alpha * cos)
        owner = {}
        for (i, y, x), v in s.items():  # every pixel goes to its most similar centre
            if (y, x) not in owner or v > s[owner[(y, x)], y, x]:
                owner[(y, x)] = i
        for i in range(N):
            if not in_view[0, 0, i]:
                assert torch.equal(out[0, i], torch.zeros(C))  # seen by no camera: nothing fused
                continue
            num, den = x_v[:, rows[i], cols[i]].clone(), 1.0
            for (y, x), j in owner.items():
                if j == i:
                    num += s[i, y, x] * x_v[:, y, x]
                    den += s[i, y, x]
            assert torch.allclose(out[0, i], fuser.proj(num / den), atol=1e-5), i
        # the two points of region 0 split its 6 pixels between them: each pixel counted once
        assert (
            sorted(owner[(y, x)] for y in range(2) for x in range(3)).count(0)
            + sorted(owner[(y, x)] for y in range(2) for x in range(3)).count(1)
            == 6
        )


def test_point_sampling_fusion_is_epnet_li_fusion_at_the_projection():
    torch.manual_seed(1)
    C, Ci, h, w = 4, 3, 5, 7
    fuser = PointSamplingFusion(channels=C, image_channels=Ci, cameras=2)
    rows, cols = [1, 3, 4], [2, 6, 0]
    ref = torch.cat([_pixel_ref(rows, cols, h, w), _pixel_ref([0, 0, 0], [0, 1, 2], h, w)], 1)  # (1, 2, 3, 2)
    in_view = torch.tensor([[[True, True, False], [True, False, False]]])
    image = torch.randn(1, 2, Ci, h, w)
    feats = torch.randn(1, 3, C)
    out = fuser(feats, torch.zeros(1, 3, 3), image, ref, in_view)
    with torch.no_grad():
        for i, expect_cams in enumerate([(0, 1), (0,), ()]):
            if not expect_cams:
                f_i = torch.zeros(Ci)
            else:
                picks = {0: image[0, 0, :, rows[i], cols[i]], 1: image[0, 1, :, 0, i]}
                f_i = sum(picks[k] for k in expect_cams) / len(expect_cams)  # mean over seeing cameras
            f_i = fuser.image_proj(f_i)
            gate = torch.sigmoid(fuser.gate_out(torch.tanh(fuser.gate_lidar(feats[0, i]) + fuser.gate_image(f_i))))
            expected = torch.relu(fuser.fuse(torch.cat([feats[0, i], gate * f_i])))
            assert torch.allclose(out[0, i], expected, atol=1e-5), i


def test_window_attention_sees_exactly_its_window_of_pixels():
    torch.manual_seed(2)
    C, Ci, h, w, window = 8, 3, 12, 16, 3
    fuser = WindowAttentionFusion(channels=C, image_channels=Ci, heads=2, window=window, cameras=1).eval()
    ref = _pixel_ref([6], [8], h, w)
    in_view = torch.ones(1, 1, 1, dtype=torch.bool)
    feats, xyz = torch.randn(1, 1, C), torch.randn(1, 1, 3)
    image = torch.randn(1, 1, Ci, h, w)
    base = fuser(feats, xyz, image, ref, in_view)
    outside = image.clone()
    outside[..., :, :7] += 5.0  # columns 0..6, the window is 7..9
    outside[..., :5, :] += 5.0  # rows 0..4, the window is 5..7
    assert torch.allclose(fuser(feats, xyz, outside, ref, in_view), base, atol=1e-6)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inside = image.clone()
            inside[..., 6 + dy, 8 + dx] += 5.0
            assert not torch.allclose(fuser(feats, xyz, inside, ref, in_view), base, atol=1e-4), (dy, dx)
    # one head, one pixel window with zero bias: attention weight 1, output = projected value
    single = WindowAttentionFusion(channels=C, image_channels=Ci, heads=1, window=1, cameras=1).eval()
    kv = single.key_value(image[0])[:, C:, 6, 8]  # (1, C) the value half at the pixel
    assert torch.allclose(single(feats, xyz, image, ref, in_view)[0], single.output_proj(kv), atol=1e-5)
    assert math.isclose(float(single.relative_bias.numel()), 1.0)
