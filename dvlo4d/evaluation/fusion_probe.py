"""How much of a fused feature comes from the image, and how much of that depends on the image.

Sparse Query Fusion ends in the global adaptive fusion ``F_G = (A_P F_P + A_L F_L) / (A_P + A_L)``
(Section III-B; DVLO, IRMVLab/DVLO). For every level that fuses, :func:`image_dependence` reads
``F_P`` (LiDAR) and ``F_L`` (the attended image features) as the network encodes a frame and
reports, over the points some camera sees (``points_seen``: their share of the level's points)

* ``gate_image``: the mean image gate ``A_L / (A_P + A_L)`` (0.5 = equal weight),
* ``image_term``: ``|A_L F_L / (A_P + A_L)| / |F_G|``, the image term's share of the fused norm,
* ``noise_change``: ``|F_L(noise) - F_L(image)| / |F_L(image)|`` with the images replaced by
  noise of their own per-channel mean and SD (:mod:`dvlo4d.evaluation.interventions`).

A level can give the image a large share of the feature and still leave the pose unmoved when the
image is noise; ``dvlo4d study --diagnose`` reports both.
"""

from __future__ import annotations

import torch

from dvlo4d.data.clip_batch import ClipBatch
from dvlo4d.evaluation.interventions import Intervened
from dvlo4d.model.fusion import GlobalAdaptiveFusion, LevelFusion, camera_references
from dvlo4d.model.predict import frame_inputs


@torch.no_grad()
def image_dependence(net: torch.nn.Module, batch: ClipBatch, frame: int = 0, seed: int = 0) -> list[dict]:
    """Per fusing level, in the network's module order (empty for a LiDAR-only network):
    ``points_seen``, ``gate_image``, ``image_term`` and ``noise_change`` of frame ``frame`` of
    ``batch`` (module docstring)."""
    levels_ = [m for m in net.modules() if isinstance(m, LevelFusion)]
    if not levels_:
        return []
    seen: dict[int, tuple[torch.Tensor, ...]] = {}

    def keep_mask(level: LevelFusion, inputs: tuple, out: torch.Tensor) -> None:
        features, xyz, _, lidar_to_image, image_size, padded_hw = inputs
        pts = xyz.reshape(xyz.shape[0], -1, 3)  # (B, N, 3)
        _, in_view = camera_references(pts, (pts != 0).any(-1), lidar_to_image, image_size, padded_hw, level.max_depth)
        seen[id(level)] = (in_view.any(1),)  # (B, N): the fusion mask of LevelFusion

    def keep_inputs(fuser: GlobalAdaptiveFusion, inputs: tuple, out: torch.Tensor) -> None:
        seen[id(fuser)] = (inputs[0], inputs[1], out)  # F_P, F_L, F_G: (B, N, C)

    hooks = [m.register_forward_hook(keep_mask) for m in levels_]
    hooks += [m.global_fusion.register_forward_hook(keep_inputs) for m in levels_]
    inputs = frame_inputs(batch, frame)
    was_training = net.training
    net.eval()
    try:
        net.encode(inputs)
        real = dict(seen)
        Intervened(net, "image_noise", seed=seed).encode(inputs)
        noise = dict(seen)
    finally:
        for h in hooks:
            h.remove()
        net.train(was_training)
    out = []
    for level in levels_:
        fuser = level.global_fusion
        (mask,), (lidar, fused, fused_g), fused_noise = real[id(level)], real[id(fuser)], noise[id(fuser)][1]
        lidar, fused, fused_g, fused_noise = (x[mask] for x in (lidar, fused, fused_g, fused_noise))  # (n, C)
        a_p = torch.sigmoid(fuser.gate_lidar(lidar))
        a_l = torch.sigmoid(fuser.gate_image(fused))
        share = a_l / (a_p + a_l).clamp_min(1e-6)  # (n, C)
        out.append(
            {
                "points_seen": float(mask.float().mean()),
                "gate_image": float(share.mean()),
                "image_term": float((share * fused).norm() / fused_g.norm().clamp_min(1e-12)),
                "noise_change": float((fused_noise - fused).norm() / fused.norm().clamp_min(1e-12)),
            }
        )
    return out
