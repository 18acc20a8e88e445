"""Sparse Query Fusion with N_c > 1 cameras (Section III-B, Eq. 1-2).

Eq. 1 sums over the cameras k a point projects into; the attention (Eq. 2) is a softmax over
cameras x sampling points restricted to those cameras; a point seen by no camera is outside the
fusion mask and keeps its LiDAR feature. Everything is checked against hand geometry, a naive
loop implementation of Eq. 1-2, or observable behaviour (gradients, invariances), never against
the module re-run.
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from dvlo4d.config import load_config, to_dict
from dvlo4d.data.clip_batch import ClipBatch
from dvlo4d.model.fusion import LevelFusion, SparseQueryFusion, camera_references
from dvlo4d.model.network import DVLO4D
from dvlo4d.model.predict import frame_inputs
from tests.helpers.batches import clip_batch
from tests.helpers.paths import REPO

TINY = REPO / "conf" / "experiment" / "tiny.yaml"

# ---------------------------------------------------------------------------------------- geometry
# LiDAR frame: x forward, y left, z up. Camera frame: x right, y down, z forward (optical axis).
F_PX, CX, CY = 40.0, 47.5, 31.5  # 96 x 64 px cameras, principal point at the image centre
PADDED = (80, 128)  # (h, w) of the padded image tensor
MAX_DEPTH = 70.4
# (yaw deg, position in the LiDAR frame, valid (h, w)); half horizontal FOV atan(48/40) = 50.2 deg
CAMERAS = [
    (0.0, (0.5, 0.0, 0.0), (64, 96)),
    (35.0, (0.4, 0.3, 0.0), (64, 96)),
    (-90.0, (0.0, -0.4, 0.1), (48, 96)),  # bottom 16 rows cropped away
]
POINTS = np.array(
    [
        [8.0, 2.0, 0.5],  # 0: cameras 0 and 1
        [-1.0, -9.0, 0.3],  # 1: camera 2 only
        [-10.0, 1.0, 0.0],  # 2: behind every camera
        [90.0, 5.0, 1.0],  # 3: in the FOV of cameras 0 and 1 but beyond max_depth
        [0.0, -5.0, -2.5],  # 4: projects into camera 2's padded rows (v ~ 54 >= 48): not seen
        [3.0, 5.0, 0.0],  # 5: camera 1 only (u < 0 in camera 0)
        [8.0, 2.0, 0.5],  # 6: same place as point 0 but an invalid (empty) pixel
        [6.0, -6.0, 0.0],  # 7: cameras 0 and 2
    ]
)
VALID = np.array([True, True, True, True, True, True, False, True])
# hand-written fusion mask (camera x point), derived in the comments above
EXPECTED_IN_VIEW = np.array([[1, 0, 0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, 1, 0, 0], [0, 1, 0, 0, 0, 0, 0, 1]], dtype=bool)
TWO_CAM, CAM2_ONLY, UNSEEN = 0, 1, [2, 3, 4, 6]


def pinhole(yaw_deg: float, position, f: float = F_PX, cx: float = CX, cy: float = CY) -> np.ndarray:
    """3 x 4 LiDAR -> image projection K [R | -R t] of a camera at ``position`` looking along yaw."""
    psi = math.radians(yaw_deg)
    R = np.array(
        [
            [math.sin(psi), -math.cos(psi), 0.0],  # camera x (right)
            [0.0, 0.0, -1.0],  # camera y (down)
            [math.cos(psi), math.sin(psi), 0.0],  # camera z (forward)
        ]
    )
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    t = np.asarray(position, dtype=np.float64)
    return K @ np.concatenate([R, -(R @ t)[:, None]], 1)


def hand_projection(p, yaw_deg: float, position) -> tuple[float, float, float]:
    """(u, v, depth) from trigonometry, without matrices: delta is the azimuth off the axis."""
    rx, ry, rz = (np.asarray(p, dtype=np.float64) - np.asarray(position, dtype=np.float64)).tolist()
    delta = math.atan2(ry, rx) - math.radians(yaw_deg)
    depth = math.hypot(rx, ry) * math.cos(delta)
    return CX - F_PX * math.tan(delta), CY - F_PX * rz / depth, depth


def camera_tensors(cameras=CAMERAS) -> tuple[torch.Tensor, torch.Tensor]:
    """lidar_to_image (1, N_c, 3, 4) and image_size (1, N_c, 2)."""
    l2i = torch.tensor(np.stack([pinhole(y, p) for y, p, _ in cameras]), dtype=torch.float32)[None]
    size = torch.tensor([s for _, _, s in cameras])[None]
    return l2i, size


def hand_mask_and_refs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """in_view (N_c, N), ref (N_c, N, 2) and depth (N_c, N) computed by hand_projection."""
    Nc, N = len(CAMERAS), len(POINTS)
    in_view, ref, depth = np.zeros((Nc, N), bool), np.zeros((Nc, N, 2)), np.zeros((Nc, N))
    for k, (yaw, pos, (hk, wk)) in enumerate(CAMERAS):
        for i, p in enumerate(POINTS):
            u, v, d = hand_projection(p, yaw, pos)
            depth[k, i] = d
            ref[k, i] = ((u + 0.5) / PADDED[1], (v + 0.5) / PADDED[0])
            in_view[k, i] = VALID[i] and 0 < d <= MAX_DEPTH and 0 <= u < wk and 0 <= v < hk
    return in_view, ref, depth


def geometry_refs() -> tuple[torch.Tensor, torch.Tensor]:
    l2i, size = camera_tensors()
    xyz = torch.tensor(POINTS, dtype=torch.float32)[None]
    return camera_references(xyz, torch.tensor(VALID)[None], l2i, size, PADDED, MAX_DEPTH)


def test_camera_references_match_hand_projection_for_three_cameras():
    hand_in_view, hand_ref, depth = hand_mask_and_refs()
    assert np.array_equal(hand_in_view, EXPECTED_IN_VIEW)  # the scene is what the comments say
    l2i, size = camera_tensors()
    xyz = torch.tensor(POINTS, dtype=torch.float32)
    valid = torch.tensor(VALID)
    # batch of 2: the second element holds the points in reverse order
    ref, in_view = camera_references(
        torch.stack([xyz, xyz.flip(0)]),
        torch.stack([valid, valid.flip(0)]),
        l2i.expand(2, -1, -1, -1),
        size.expand(2, -1, -1),
        PADDED,
        MAX_DEPTH,
    )
    assert ref.shape == (2, 3, 8, 2) and in_view.shape == (2, 3, 8) and in_view.dtype == torch.bool
    assert np.array_equal(in_view[0].numpy(), EXPECTED_IN_VIEW)
    assert np.array_equal(in_view[1].numpy(), EXPECTED_IN_VIEW[:, ::-1])
    front = depth > 0.5  # the reference point is meaningful in front of the camera
    assert np.allclose(ref[0].numpy()[front], hand_ref[front], atol=2e-6)
    assert np.allclose(ref[1].numpy()[:, ::-1][front], hand_ref[front], atol=2e-6)
    # image_size is per camera: camera 2 with a full-height image sees point 4
    full = size.clone()
    full[0, 2] = torch.tensor([64, 96])
    _, in_view_full = camera_references(xyz[None], valid[None], l2i, full, PADDED, MAX_DEPTH)
    expected = EXPECTED_IN_VIEW.copy()
    expected[2, 4] = True
    assert np.array_equal(in_view_full[0].numpy(), expected)
    # and a larger max_depth brings point 3 into cameras 0 and 1
    _, in_view_far = camera_references(xyz[None], valid[None], l2i, size, PADDED, 100.0)
    assert in_view_far[0, :, 3].tolist() == [True, True, False]


# ------------------------------------------------------------------------------------- the module
C, CI, HEADS, M = 16, 6, 2, 3
LEVEL_HW = (20, 32)  # a feature level of the padded 80 x 128 image (stride 4)


def perturbed_sqf(cameras: int = 3, seed: int = 0, offset_weight: float = 0.0, **dims) -> SparseQueryFusion:
    """SQF with seeded random weights; the zero-initialised query / attention projections are
    made non-zero so the attention is not uniform. Offsets: random per-camera biases in
    [-2.5, 2.5] level pixels, query-dependent only if ``offset_weight`` > 0."""
    c, ci, heads, points = dims.get("c", C), dims.get("ci", CI), dims.get("heads", HEADS), dims.get("points", M)
    torch.manual_seed(seed)
    sqf = SparseQueryFusion(channels=c, image_channels=ci, heads=heads, points=points, cameras=cameras)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        sqf.query_proj.weight.normal_(0.0, 0.5, generator=g)
        sqf.query_proj.bias.normal_(0.0, 0.5, generator=g)
        sqf.attention_weights.weight.normal_(0.0, 0.3, generator=g)
        sqf.attention_weights.bias.normal_(0.0, 1.0, generator=g)
        if offset_weight:
            sqf.sampling_offsets.weight.normal_(0.0, offset_weight, generator=g)
        sqf.sampling_offsets.bias.uniform_(-2.5, 2.5, generator=g)
        sqf.key_value.bias.normal_(0.0, 0.1, generator=g)
    return sqf


def sqf_inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(1, len(POINTS), C, generator=g)
    xyz = torch.tensor(POINTS, dtype=torch.float32)[None]
    image = torch.randn(1, 3, CI, *LEVEL_HW, generator=g)
    ref, in_view = geometry_refs()
    return feats, xyz, image, ref, in_view


def bilinear_footprint(ref_xy: torch.Tensor, offsets: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Bool (h, w) map of the pixels a bilinear sample at ref * (w, h) - 0.5 + offset may touch."""
    h, w = hw
    out = torch.zeros(h, w, dtype=torch.bool)
    for off in offsets.reshape(-1, 2):
        x = float(ref_xy[0]) * w - 0.5 + float(off[0])
        y = float(ref_xy[1]) * h - 0.5 + float(off[1])
        for yy in (math.floor(y), math.floor(y) + 1):
            for xx in (math.floor(x), math.floor(x) + 1):
                if 0 <= yy < h and 0 <= xx < w:
                    out[yy, xx] = True
    return out


def test_two_camera_point_samples_both_cameras_near_its_projection_and_not_the_third():
    sqf = perturbed_sqf()
    feats, xyz, image, ref, in_view = sqf_inputs()
    image.requires_grad_(True)
    out = sqf(feats, xyz, image, ref, in_view)
    (grad,) = torch.autograd.grad(out[0, TWO_CAM].square().sum(), image, retain_graph=True)
    support = grad[0].abs().sum(1) != 0  # (N_c, h, w)
    assert support[0].any() and support[1].any()  # samples from BOTH cameras
    assert not support[2].any() and (grad[0, 2] == 0).all()  # exactly nothing from camera 2
    # the support lies inside the bilinear footprints of ref + offset (offsets = the biases here)
    offsets = sqf.sampling_offsets.bias.detach().view(HEADS, 3, M, 2)
    for k in (0, 1):
        allowed = bilinear_footprint(ref[0, k, TWO_CAM], offsets[:, k], LEVEL_HW)
        assert not (support[k] & ~allowed).any(), k
        assert support[k].sum() >= 4  # several distinct samples
    # the gradient of a camera-2-only point lives in camera 2 only
    (grad1,) = torch.autograd.grad(out[0, CAM2_ONLY].square().sum(), image)
    assert (grad1[0, :2] == 0).all() and (grad1[0, 2] != 0).any()
    # observable: camera 1's features change the point's output, camera 2's do not
    with torch.no_grad():
        base = sqf(feats, xyz, image, ref, in_view)
        for k, changes in ((0, True), (1, True), (2, False)):
            other = image.clone()
            other[0, k] = torch.randn(CI, *LEVEL_HW, generator=torch.Generator().manual_seed(7 + k))
            moved = sqf(feats, xyz, other, ref, in_view)
            assert (not torch.equal(moved[0, TWO_CAM], base[0, TWO_CAM])) == changes, k
            assert (not torch.equal(moved[0, CAM2_ONLY], base[0, CAM2_ONLY])) == (k == 2), k


def test_attention_is_one_softmax_over_the_visible_cameras_and_points():
    """Constant features per camera make every sample of camera k the value V_k, so per head the
    output (before output_proj) is sum_k A_hk V_hk with A_hk the attention mass on camera k."""
    sqf = perturbed_sqf().double()
    feats, xyz, _, ref, in_view = sqf_inputs()
    feats, xyz = feats.double(), xyz.double()
    # all samples of the two-camera point stay well inside the level (offsets <= 2.5 px)
    for k in (0, 1):
        x, y = ref[0, k, TWO_CAM, 0] * LEVEL_HW[1], ref[0, k, TWO_CAM, 1] * LEVEL_HW[0]
        assert 4 < x < LEVEL_HW[1] - 4 and 4 < y < LEVEL_HW[0] - 4
    g = torch.Generator().manual_seed(3)
    consts = torch.randn(3, CI, generator=g, dtype=torch.float64)

    def run(c):
        image = c[None, :, :, None, None].expand(1, 3, CI, *LEVEL_HW).contiguous()
        with torch.no_grad():
            return sqf(feats, xyz, image, ref, in_view)[0, TWO_CAM]

    W_kv, b_kv = sqf.key_value.weight[:, :, 0, 0].detach(), sqf.key_value.bias.detach()
    W_o, b_o = sqf.output_proj.weight.detach(), sqf.output_proj.bias.detach()

    def value(c):  # (H, d) value of a constant feature
        return (W_kv[C:] @ c + b_kv[C:]).view(HEADS, C // HEADS)

    # cameras 0 and 1 identical, camera 2 wildly different: output = V exactly, i.e. the masses on
    # the two seen cameras sum to 1 (a per-camera softmax would give 2 V) and camera 2 gets none
    same = torch.stack([consts[0], consts[0], 50.0 * consts[2]])
    assert torch.allclose(run(same), W_o @ value(consts[0]).reshape(-1) + b_o, atol=1e-10)
    # distinct cameras: recover the per-head mass on camera 0 from the output
    pre = torch.linalg.solve(W_o, run(consts) - b_o).view(HEADS, C // HEADS)
    v0, v1 = value(consts[0]), value(consts[1])
    for h in range(HEADS):
        a0 = torch.dot(pre[h] - v1[h], v0[h] - v1[h]) / (v0[h] - v1[h]).square().sum()
        assert torch.allclose(pre[h], a0 * v0[h] + (1 - a0) * v1[h], atol=1e-9)  # a convex pair
        assert 0.02 < a0 < 0.98, (h, a0)  # mass on both cameras
        # the independent expectation: one softmax over the 2 x M logits of cameras 0 and 1
        query = feats[0, TWO_CAM] + sqf.position(xyz[0, TWO_CAM])
        q = (sqf.query_proj.weight @ query + sqf.query_proj.bias).view(HEADS, -1)[h]
        prior = (sqf.attention_weights.weight @ query + sqf.attention_weights.bias).view(HEADS, 3, M)[h]
        keys = [(W_kv[:C] @ consts[k] + b_kv[:C]).view(HEADS, -1)[h] for k in (0, 1)]
        logits = torch.stack([torch.dot(q, keys[k]) / math.sqrt(C // HEADS) + prior[k] for k in (0, 1)])  # (2, M)
        expected = logits.exp()[0].sum() / logits.exp().sum()
        assert torch.allclose(a0.detach(), expected.detach(), atol=1e-9), h


def _bilinear(fmap: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """fmap (C, h, w) at pixel coordinates (x, y), zeros outside (a hand-written grid_sample)."""
    _, h, w = fmap.shape
    x0, y0 = math.floor(x), math.floor(y)
    out = torch.zeros(fmap.shape[0], dtype=fmap.dtype)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < h and 0 <= xx < w:
                out = out + wx * wy * fmap[:, yy, xx]
    return out


def naive_sqf(sqf: SparseQueryFusion, feats, xyz, image, ref, in_view) -> torch.Tensor:
    """Eq. 1-2 with loops: per query and head, the keys / values sampled at ref + offset in every
    camera that sees the query, one softmax over all of them (content + alpha prior)."""
    B, N, Cq = feats.shape
    Nc, _, h, w = image.shape[1:]
    H, Mp = sqf.heads, sqf.points
    d = Cq // H
    p = {n: t.detach() for n, t in sqf.named_parameters()}
    kv = torch.einsum("bkchw,oc->bkohw", image, p["key_value.weight"][:, :, 0, 0]) + p["key_value.bias"][:, None, None]
    out = torch.zeros(B, N, Cq, dtype=feats.dtype)
    for b in range(B):
        for i in range(N):
            pos = torch.relu(p["position.0.weight"] @ xyz[b, i] + p["position.0.bias"])
            query = feats[b, i] + p["position.2.weight"] @ pos + p["position.2.bias"]
            offsets = (p["sampling_offsets.weight"] @ query + p["sampling_offsets.bias"]).view(H, Nc, Mp, 2)
            prior = (p["attention_weights.weight"] @ query + p["attention_weights.bias"]).view(H, Nc, Mp)
            q = (p["query_proj.weight"] @ query + p["query_proj.bias"]).view(H, d)
            heads = []
            for hh in range(H):
                logits, values = [], []
                for k in range(Nc):
                    if not in_view[b, k, i]:
                        continue
                    for j in range(Mp):
                        s = _bilinear(
                            kv[b, k],
                            float(ref[b, k, i, 0]) * w - 0.5 + float(offsets[hh, k, j, 0]),
                            float(ref[b, k, i, 1]) * h - 0.5 + float(offsets[hh, k, j, 1]),
                        )
                        key, val = s[hh * d : (hh + 1) * d], s[Cq + hh * d : Cq + (hh + 1) * d]
                        logits.append(torch.dot(q[hh], key) / math.sqrt(d) + prior[hh, k, j])
                        values.append(val)
                if logits:
                    a = torch.softmax(torch.stack(logits), 0)
                    heads.append((a[:, None] * torch.stack(values)).sum(0))
                else:
                    heads.append(torch.zeros(d, dtype=feats.dtype))
            out[b, i] = p["output_proj.weight"] @ torch.cat(heads) + p["output_proj.bias"]
    return out


def test_sqf_equals_a_naive_loop_implementation_of_eq1_eq2():
    """Random masks (incl. all cameras / none), references partly off the image (zero padding),
    query-dependent offsets, a non-square level: the batched module equals the loops."""
    Nc, N, hw = 3, 7, (7, 11)
    sqf = perturbed_sqf(Nc, seed=4, offset_weight=0.2, c=8, ci=5, heads=2, points=3).double()
    g = torch.Generator().manual_seed(5)
    feats = torch.randn(2, N, 8, generator=g, dtype=torch.float64)
    xyz = torch.randn(2, N, 3, generator=g, dtype=torch.float64) * 5
    image = torch.randn(2, Nc, 5, *hw, generator=g, dtype=torch.float64)
    ref = torch.rand(2, Nc, N, 2, generator=g, dtype=torch.float64) * 1.2 - 0.1
    in_view = torch.rand(2, Nc, N, generator=g) < 0.5
    in_view[:, :, 0] = True
    in_view[:, :, 1] = False
    in_view[0, :, 2] = torch.tensor([False, False, True])
    with torch.no_grad():
        got = sqf(feats, xyz, image, ref, in_view)
    expected = naive_sqf(sqf, feats, xyz, image, ref, in_view)
    assert torch.allclose(got, expected, atol=1e-10), (got - expected).abs().max()


# ----------------------------------------------------------------------------------- LevelFusion
def query_fusion(cameras: int) -> LevelFusion:
    return LevelFusion(
        local=SparseQueryFusion(channels=C, image_channels=CI, heads=HEADS, points=M, cameras=cameras),
        channels=C,
        max_depth=MAX_DEPTH,
    )


def perturbed_query_fusion(cameras: int = 3, seed: int = 0) -> LevelFusion:
    fusion = query_fusion(cameras)
    fusion.local = perturbed_sqf(cameras, seed, offset_weight=0.05)
    return fusion


def fusion_inputs(seed: int = 0):
    """QueryFusion inputs on the hand geometry: the 8 points as a 2 x 4 grid; point 6 is empty."""
    g = torch.Generator().manual_seed(seed)
    xyz = torch.tensor(POINTS, dtype=torch.float32).clone()
    xyz[~torch.tensor(VALID)] = 0.0
    feats = torch.randn(len(POINTS), C, generator=g) * torch.tensor(VALID, dtype=torch.float32)[:, None]
    image = torch.randn(1, 3, CI, *LEVEL_HW, generator=g)
    l2i, size = camera_tensors()
    return feats.view(1, 2, 4, C), xyz.view(1, 2, 4, 3), image, l2i, size


def test_points_seen_by_no_camera_keep_their_lidar_feature():
    fusion = perturbed_query_fusion()
    feats, xyz, image, l2i, size = fusion_inputs()
    with torch.no_grad():
        out = fusion(feats, xyz, image, l2i, size, PADDED).view(-1, C)
        other = fusion(feats, xyz, torch.randn_like(image) * 3.0, l2i, size, PADDED).view(-1, C)
    f = feats.view(-1, C)
    for i in UNSEEN:  # behind, beyond max depth, in a camera's padding, empty pixel
        assert torch.equal(out[i], f[i]), i
        assert torch.equal(other[i], f[i]), i
    for i in (0, 1, 5, 7):  # seen by one or two cameras: fused, and moved by the images
        assert not torch.allclose(out[i], f[i], atol=1e-4), i
        assert not torch.allclose(other[i], out[i], atol=1e-4), i
    # only the cameras that see a point matter to it: changing cameras 0 and 1 leaves point 1
    # (camera 2 only) unchanged, changing camera 2 leaves point 5 (camera 1 only) unchanged
    img01, img2 = image.clone(), image.clone()
    img01[0, :2] = torch.randn(2, CI, *LEVEL_HW)
    img2[0, 2] = torch.randn(CI, *LEVEL_HW)
    with torch.no_grad():
        out01 = fusion(feats, xyz, img01, l2i, size, PADDED).view(-1, C)
        out2 = fusion(feats, xyz, img2, l2i, size, PADDED).view(-1, C)
    assert torch.equal(out01[CAM2_ONLY], out[CAM2_ONLY]) and not torch.allclose(out2[CAM2_ONLY], out[CAM2_ONLY])
    assert torch.equal(out2[5], out[5]) and not torch.allclose(out01[5], out[5])
    # point 4 projects into camera 2's padded rows, where the features are not zero here: still
    # nothing from there (its gradient w.r.t. the whole image is exactly zero)
    image = image.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(fusion(feats, xyz, image, l2i, size, PADDED).view(-1, C)[4].sum(), image)
    assert (grad == 0).all()


def _permute_camera_blocks(sqf: SparseQueryFusion, perm: list[int]) -> SparseQueryFusion:
    """Copy with the per-camera blocks of sampling_offsets / attention_weights in ``perm`` order."""
    out = copy.deepcopy(sqf)
    H, Nc, Mp = sqf.heads, sqf.cameras, sqf.points
    with torch.no_grad():
        for name, tail in (("sampling_offsets", (Mp, 2)), ("attention_weights", (Mp,))):
            layer, new = getattr(sqf, name), getattr(out, name)
            new.weight.copy_(layer.weight.view(H, Nc, *tail, -1)[:, perm].reshape(layer.weight.shape))
            new.bias.copy_(layer.bias.view(H, Nc, *tail)[:, perm].reshape(layer.bias.shape))
    return out


def test_camera_order_equivariance():
    fusion = perturbed_query_fusion(seed=1)
    feats, xyz, image, l2i, size = fusion_inputs(seed=1)
    perm = [2, 0, 1]
    permuted = copy.deepcopy(fusion)
    permuted.local = _permute_camera_blocks(fusion.local, perm)
    with torch.no_grad():
        base = fusion(feats, xyz, image, l2i, size, PADDED)
        same = permuted(feats, xyz, image[:, perm], l2i[:, perm], size[:, perm], PADDED)
        # permuting the inputs but not the parameter blocks is a different network
        mixed = fusion(feats, xyz, image[:, perm], l2i[:, perm], size[:, perm], PADDED)
    assert torch.allclose(same, base, atol=1e-6), (same - base).abs().max()
    seen = torch.tensor([0, 1, 5, 7])
    assert not torch.allclose(mixed.view(-1, C)[seen], base.view(-1, C)[seen], atol=1e-3)


def test_a_camera_that_sees_nothing_has_no_effect():
    """A 4th camera (random images, looking backwards from behind every point) on top of the same
    three per-camera parameter blocks leaves every output unchanged, and gets no gradient."""
    three = perturbed_query_fusion(seed=2)
    four = query_fusion(4)
    H = HEADS
    with torch.no_grad():
        for name, param in four.named_parameters():
            src = dict(three.named_parameters())[name]
            if name.startswith("local.sampling_offsets") or name.startswith("local.attention_weights"):
                tail = (M, 2) if "sampling_offsets" in name else (M,)
                view = param.view(H, 4, *tail, *param.shape[1:])
                view[:, :3] = src.view(H, 3, *tail, *src.shape[1:])
                view[:, 3] = torch.randn_like(view[:, 3])  # the blind camera's own block
            else:
                param.copy_(src)
    feats, xyz, image, l2i, size = fusion_inputs(seed=2)
    blind = torch.tensor(pinhole(180.0, (-20.0, 0.0, 0.0)), dtype=torch.float32)
    l2i4 = torch.cat([l2i, blind[None, None]], 1)
    size4 = torch.cat([size, torch.tensor([[[64, 96]]])], 1)
    image4 = torch.cat([image, torch.randn(1, 1, CI, *LEVEL_HW)], 1).requires_grad_(True)
    with torch.no_grad():
        base = three(feats, xyz, image, l2i, size, PADDED)
    out = four(feats, xyz, image4, l2i4, size4, PADDED)
    assert torch.allclose(out, base, atol=1e-6)
    out.square().sum().backward()
    assert (image4.grad[0, 3] == 0).all() and (image4.grad[0, :3] != 0).any()
    for name in ("sampling_offsets", "attention_weights"):
        grad = getattr(four.local, name).bias.grad.view(H, 4, -1)
        assert (grad[:, 3] == 0).all() and all((grad[:, k] != 0).any() for k in range(3)), name


# ------------------------------------------------------------------------------- whole network
GRID_H, GRID_W, IMG_H, IMG_W = 16, 256, 64, 192  # tiny.yaml's data section
CAM_H, CAM_W = 64, 96  # each camera's valid image, padded to IMG_H x IMG_W
RING = [(0.0, (0.3, 0.0, 0.0)), (100.0, (0.0, 0.3, 0.0)), (-100.0, (0.0, -0.3, 0.0))]


def street_scan(B: int, shift: float, g: torch.Generator) -> torch.Tensor:
    """(B, 3, H, W) grid of a box-shaped street (walls at y = +-7 m, ground 1.73 m below)."""
    el = torch.deg2rad(torch.linspace(2.0, -24.8, GRID_H))
    az = math.pi - (torch.arange(GRID_W) + 0.5) * 2 * math.pi / GRID_W
    d = torch.stack([el.cos()[:, None] * az.cos(), el.cos()[:, None] * az.sin(), el.sin()[:, None].expand(-1, GRID_W)])
    r = torch.minimum(
        torch.minimum(7.0 / d[1].abs().clamp_min(1e-3), 1.73 / (-d[2]).clamp_min(1e-3)),
        torch.full((GRID_H, GRID_W), 25.0),
    )
    r = r + 0.05 * torch.rand(B, GRID_H, GRID_W, generator=g)
    xyz = d[None] * r[:, None] + torch.tensor([shift, 0.0, 0.0]).view(1, 3, 1, 1)
    drop = (torch.rand(B, 1, GRID_H, GRID_W, generator=g) < 0.1).expand(B, 3, GRID_H, GRID_W)
    return torch.where(drop, torch.zeros_like(xyz), xyz)


def ring_batch(B: int, frames: int, cameras: int = 3, seed: int = 0) -> ClipBatch:
    """A hand-made multi-camera clip in the batch contract of docs/INTERFACES.md."""
    g = torch.Generator().manual_seed(seed)
    grids = torch.stack([street_scan(B, -0.8 * t, g) for t in range(frames)], 1)
    images = torch.zeros(B, frames, cameras, 3, IMG_H, IMG_W)
    images[..., :CAM_H, :CAM_W] = torch.randn(B, frames, cameras, 3, CAM_H, CAM_W, generator=g)
    l2i = torch.tensor(
        np.stack([pinhole(y, p, f=40.0, cx=47.5, cy=31.5) for y, p in RING[:cameras]]), dtype=torch.float32
    )
    rel = torch.eye(4).repeat(B, frames - 1, 1, 1)
    rel[..., 0, 3] = 0.8
    return clip_batch(
        B,
        frames - 1,
        sub_clip_len=frames - 1,
        grids=grids,
        images=images,
        lidar_to_image=l2i.expand(B, frames, cameras, 3, 4).contiguous(),
        image_size=torch.tensor([CAM_H, CAM_W]).expand(B, cameras, 2).contiguous(),
        rel_poses=rel,
    )


def tiny_config(**extra):
    overrides = {"model.num_cameras": 3, "data.image_h": IMG_H, "data.image_w": IMG_W, **extra}
    return load_config(TINY, [f"{k}={v}" for k, v in overrides.items()])


def test_tiny_dvlo4d_forward_with_three_cameras_and_wrong_camera_count():
    cfg = tiny_config()
    torch.manual_seed(0)
    net = DVLO4D(cfg.model).eval()
    batch = ring_batch(2, 2)
    # the ring cameras do see the scan at every level (so the fusion is exercised)
    with torch.no_grad():
        enc = net.encode(frame_inputs(batch, 1))
        for xyz_l in enc.xyz:
            pts = xyz_l.reshape(2, -1, 3)
            _, in_view = camera_references(
                pts, (pts != 0).any(-1), batch.lidar_to_image[:, 1], batch.image_size, (IMG_H, IMG_W), MAX_DEPTH
            )
            assert in_view.any(-1).all()  # every camera sees points
        out = net(frame_inputs(batch, 0), frame_inputs(batch, 1), net.init_memory(2))
    assert len(out.q) == len(out.t) == 4
    for q, t in zip([*out.q, out.q_re], [*out.t, out.t_re]):
        assert q.shape == (2, 4) and t.shape == (2, 3)
        assert torch.isfinite(q).all() and torch.isfinite(t).all()
        assert torch.allclose(q.norm(dim=-1), torch.ones(2), atol=1e-5)
    # a batch with 2 cameras for a model built for 3
    two = ring_batch(2, 2, cameras=2)
    with pytest.raises(ValueError, match="3 cameras, got 2"):
        net.encode(frame_inputs(two, 0))
    # images of 3 cameras but the projections / sizes of 2 (or 1): an error, not a broadcast
    for n in (1, 2):
        bad = ring_batch(2, 2, cameras=n)
        with pytest.raises(ValueError, match="camera"):
            net.encode(replace(frame_inputs(batch, 0), lidar_to_image=bad.lidar_to_image[:, 0]))
        with pytest.raises(ValueError, match="camera"):
            net.encode(replace(frame_inputs(batch, 0), image_size=bad.image_size))


def test_training_step_gives_gradients_to_every_camera_block():
    from dvlo4d.training.lit import DVLO4DModule

    # identity-initialised pose outputs (zero weights) pass no gradient down at step 0; the
    # reference init does, which is what this test needs
    module = DVLO4DModule(to_dict(tiny_config(**{"model.pose_init": "default"})))
    module.train()
    batch = ring_batch(1, 3, seed=1)  # a 3-frame clip: 2 pairs, one sub-clip
    torch.manual_seed(0)
    loss, frames, _ = module.run_sub_clip(batch, 0, 2, module.net.init_memory(1))
    assert len(frames) == 2 and torch.isfinite(loss)
    loss.backward()
    H, Nc = module.cfg.model.sqf_heads, 3
    for level, fusion in enumerate(module.net.encoder.fusion):
        for name in ("sampling_offsets", "attention_weights"):
            grad = getattr(fusion.local, name).bias.grad
            assert grad is not None and torch.isfinite(grad).all(), (level, name)
            per_camera = grad.view(H, Nc, -1)
            for k in range(Nc):
                assert (per_camera[:, k] != 0).any(), (level, name, k)
    for n, p in module.named_parameters():
        if p.grad is not None:
            assert torch.isfinite(p.grad).all(), n
