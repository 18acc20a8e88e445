"""The local fusion strategies Table VII compares with Sparse Query Fusion (``model.fusion``).

Each replaces only the local LiDAR-image fusion of a level; the global adaptive fusion and the
fusion mask around it (:class:`dvlo4d.model.fusion.LevelFusion`) are the same for every row, so
the table compares the local fusers alone. All share SQF's interface: LiDAR features
``F_P`` (B, N, C), their points (B, N, 3), one image level (B, N_c, C_img, h, w), the normalised
reference points ``T_k(P_i)`` (B, N_c, N, 2) and the per-camera fusion mask (B, N_c, N); the
output (B, N, C) is the local fused feature ``F_L`` (rows outside every camera are masked by the
caller). With several cameras each strategy fuses per camera and averages over the cameras that
see the point (the sum over k of Eq. 1, normalised).

* ``"attention"`` (Table VII row "Attention", Swin Transformer [liu2021swin]; the DVLO code
  imported TransLO's cross-modal Swin layer for it): dense window attention. Every LiDAR query
  attends, with multi-head scaled dot-product attention and a learned relative-position bias per
  head and window cell (Swin's bias table), to all ``window x window`` feature pixels around its
  projection. [ours] the window is centred on each projection instead of Swin's fixed (shifted)
  partition: with one fusion per level there is no second, shifted layer to join partitions.
* ``"cnn"`` (row "CNN", EPNet's LI-Fusion [huang2020epnet]): the image feature at the
  projection (bilinear, one point, no learned offsets) is gated by
  ``w = sigmoid(FC(tanh(FC(F_P) + FC(F_I))))`` (one weight per point) and fused with the LiDAR
  feature by ``FC([F_P, w F_I])`` + ReLU (EPNet's conv1d + BN + ReLU, without the BN, whose
  batch statistics would mix in-view and out-of-view points).
* ``"clustering"`` (row "Clustering", DVLO's local fuser ``context_cluster.Cluster`` [liu2024dvlo],
  after Context Clusters): the image level is cut into regions of ``cluster_region`` feature
  pixels (DVLO: 8 x 27 at every level). Every point is a cluster centre ``c_i = x_f(T(P_i))``
  (bilinear); each pixel j of a region joins the most similar centre of that region (hard
  assignment by ``s_ij = sigmoid(beta + alpha cos(c_i, x_f[j]))``, alpha = 1, beta = 0 learnable),
  and ``F_L^i = (sum_{j in cluster i} s_ij x_v[j] + x_v(T(P_i))) / (sum_j s_ij + 1)``, then a
  linear projection. [ours] vectorised without DVLO's per-region capacity caps and Python loops;
  ties of ``s`` (measure zero) assign a pixel to every tied centre.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dvlo4d.model.layers import make_mlp, masked_softmax


def _sample(maps: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``maps`` (B', C, h, w) at ``ref`` (B', N, S, 2) in [0, 1] -> (B', N, S, C)."""
    out = F.grid_sample(maps, 2.0 * ref - 1.0, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.permute(0, 2, 3, 1)  # (B', C, N, S) -> (B', N, S, C)


def _camera_mean(per_camera: torch.Tensor, in_view: torch.Tensor) -> torch.Tensor:
    """Mean of (B, N_c, N, C) over the cameras that see each point (in_view (B, N_c, N)) -> (B, N, C);
    zeros for a point no camera sees."""
    w = in_view.unsqueeze(-1).to(per_camera.dtype)
    return (per_camera * w).sum(1) / w.sum(1).clamp_min(1.0)


def _check(image_features: torch.Tensor, ref: torch.Tensor, in_view: torch.Tensor, cameras: int, N: int) -> None:
    B, Nc = image_features.shape[:2]
    if Nc != cameras:
        raise ValueError(f"local fusion built for {cameras} cameras, got image features of {Nc}")
    if ref.shape[:3] != (B, Nc, N) or in_view.shape != (B, Nc, N):
        raise ValueError(
            f"references {tuple(ref.shape)} / fusion mask {tuple(in_view.shape)} do not match "
            f"(B, N_c, N) = {(B, Nc, N)}"
        )


class WindowAttentionFusion(nn.Module):
    """``"attention"``: multi-head attention of each LiDAR query over the dense window of image
    feature pixels around its projection (module docstring)."""

    def __init__(self, *, channels: int, image_channels: int, heads: int, window: int, cameras: int) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"{heads} heads do not divide {channels} channels")
        self.heads, self.window, self.cameras = heads, window, cameras
        self.position = make_mlp(3, [channels, channels], activation="relu")
        self.query_proj = nn.Linear(channels, channels)
        self.key_value = nn.Conv2d(image_channels, 2 * channels, 1)  # linear: commutes with sampling
        self.relative_bias = nn.Parameter(torch.zeros(heads, window * window))  # Swin's bias table
        nn.init.trunc_normal_(self.relative_bias, std=0.02)
        self.output_proj = nn.Linear(channels, channels)
        r = torch.arange(window, dtype=torch.float32) - (window - 1) / 2
        dy, dx = torch.meshgrid(r, r, indexing="ij")
        self.register_buffer("cells", torch.stack([dx, dy], -1).reshape(-1, 2), persistent=False)  # (S, 2) pixels

    def forward(
        self,
        features: torch.Tensor,
        xyz: torch.Tensor,
        image_features: torch.Tensor,
        ref: torch.Tensor,
        in_view: torch.Tensor,
    ) -> torch.Tensor:
        """features (B, N, C), xyz (B, N, 3), image_features (B, N_c, C_img, h, w), ref (B, N_c, N, 2),
        in_view (B, N_c, N) -> (B, N, C)."""
        B, N, C = features.shape
        _check(image_features, ref, in_view, self.cameras, N)
        Nc, _, h, w = image_features.shape[1:]
        H, d, S = self.heads, C // self.heads, self.cells.shape[0]
        query = features + self.position(xyz)  # (B, N, C)
        loc = ref.unsqueeze(3) + self.cells / self.cells.new_tensor([w, h])  # (B, Nc, N, S, 2)
        kv = _sample(self.key_value(image_features.flatten(0, 1)), loc.flatten(0, 1))  # (B*Nc, N, S, 2C)
        kv = kv.view(B, Nc, N, S, 2, H, d)
        keys, values = kv[..., 0, :, :], kv[..., 1, :, :]  # (B, Nc, N, S, H, d)
        q = self.query_proj(query).view(B, 1, N, 1, H, d)
        logits = (q * keys).sum(-1) / math.sqrt(d) + self.relative_bias.t()  # (B, Nc, N, S, H)
        logits = logits.permute(0, 2, 4, 1, 3).reshape(B, N, H, Nc * S)
        mask = in_view.permute(0, 2, 1)[:, :, None, :, None].expand(B, N, H, Nc, S).reshape(B, N, H, Nc * S)
        attn = masked_softmax(logits, mask, dim=-1).view(B, N, H, Nc, S, 1)
        out = (attn * values.permute(0, 2, 4, 1, 3, 5)).sum((3, 4))  # (B, N, H, d)
        return self.output_proj(out.reshape(B, N, C))


class PointSamplingFusion(nn.Module):
    """``"cnn"``: EPNet LI-Fusion of the image feature sampled at each projection (module docstring)."""

    def __init__(self, *, channels: int, image_channels: int, cameras: int) -> None:
        super().__init__()
        self.cameras = cameras
        self.image_proj = nn.Linear(image_channels, channels)
        self.gate_lidar = nn.Linear(channels, channels)
        self.gate_image = nn.Linear(channels, channels)
        self.gate_out = nn.Linear(channels, 1)
        self.fuse = nn.Linear(2 * channels, channels)

    def forward(
        self,
        features: torch.Tensor,
        xyz: torch.Tensor,
        image_features: torch.Tensor,
        ref: torch.Tensor,
        in_view: torch.Tensor,
    ) -> torch.Tensor:
        """features (B, N, C), image_features (B, N_c, C_img, h, w), ref (B, N_c, N, 2),
        in_view (B, N_c, N) -> (B, N, C); ``xyz`` is unused (the projection is in ``ref``)."""
        B, N, _ = features.shape
        _check(image_features, ref, in_view, self.cameras, N)
        sampled = _sample(image_features.flatten(0, 1), ref.flatten(0, 1).unsqueeze(2)).squeeze(2)  # (B*Nc, N, Ci)
        f_i = self.image_proj(_camera_mean(sampled.unflatten(0, (B, -1)), in_view))  # (B, N, C)
        w = torch.sigmoid(self.gate_out(torch.tanh(self.gate_lidar(features) + self.gate_image(f_i))))  # (B, N, 1)
        return torch.relu(self.fuse(torch.cat([features, w * f_i], -1)))


class ClusterFusion(nn.Module):
    """``"clustering"``: DVLO's context-cluster local fuser, per region of image pixels (module
    docstring)."""

    def __init__(self, *, channels: int, image_channels: int, region: list[int], cameras: int) -> None:
        super().__init__()
        self.region, self.cameras = (int(region[0]), int(region[1])), cameras
        self.similarity_proj = nn.Conv2d(image_channels, channels, 1)  # DVLO's f
        self.value_proj = nn.Conv2d(image_channels, channels, 1)  # DVLO's v
        self.alpha = nn.Parameter(torch.ones(()))
        self.beta = nn.Parameter(torch.zeros(()))
        self.proj = nn.Linear(channels, channels)

    def _regions(self, maps: torch.Tensor) -> torch.Tensor:
        """(B', C, h, w) -> (B', R, P, C): the maps zero-padded to whole regions of P = rh * rw
        pixels, region-major (row of regions, then column), pixels row-major inside a region."""
        rh, rw = self.region
        Bp, C, h, w = maps.shape
        Hr, Wr = -(-h // rh), -(-w // rw)
        x = F.pad(maps, (0, Wr * rw - w, 0, Hr * rh - h))
        x = x.view(Bp, C, Hr, rh, Wr, rw).permute(0, 2, 4, 3, 5, 1)  # (B', Hr, Wr, rh, rw, C)
        return x.reshape(Bp, Hr * Wr, rh * rw, C)

    def forward(
        self,
        features: torch.Tensor,
        xyz: torch.Tensor,
        image_features: torch.Tensor,
        ref: torch.Tensor,
        in_view: torch.Tensor,
    ) -> torch.Tensor:
        """features (B, N, C), image_features (B, N_c, C_img, h, w), ref (B, N_c, N, 2),
        in_view (B, N_c, N) -> (B, N, C); ``xyz`` is unused."""
        B, N, C = features.shape
        _check(image_features, ref, in_view, self.cameras, N)
        Nc, _, h, w = image_features.shape[1:]
        rh, rw = self.region
        Hr, Wr = -(-h // rh), -(-w // rw)
        P = rh * rw
        img = image_features.flatten(0, 1)  # (B', Ci, h, w), B' = B * Nc
        x_f, x_v = self.similarity_proj(img), self.value_proj(img)  # (B', C, h, w)
        pts = ref.flatten(0, 1)  # (B', N, 2)
        centre_f = _sample(x_f, pts.unsqueeze(2)).squeeze(2)  # (B', N, C) c_i
        centre_v = _sample(x_v, pts.unsqueeze(2)).squeeze(2)  # (B', N, C)
        # the region of each point's projection (pixel centres at integer coordinates)
        col = ((pts[..., 0] * w - 0.5).floor().long() // rw).clamp(0, Wr - 1)
        row = ((pts[..., 1] * h - 0.5).floor().long() // rh).clamp(0, Hr - 1)
        region = row * Wr + col  # (B', N)
        pixel_ok = self._regions(torch.ones_like(x_f[:, :1]))[..., 0] > 0  # (B', R, P): not padding
        reg_f, reg_v = self._regions(x_f), self._regions(x_v)  # (B', R, P, C)
        idx = region[..., None, None].expand(-1, -1, P, C)
        pix_f = torch.gather(reg_f, 1, idx)  # (B', N, P, C) the pixels of each point's region
        pix_v = torch.gather(reg_v, 1, idx)
        valid = in_view.flatten(0, 1)[..., None] & torch.gather(pixel_ok, 1, region[..., None].expand(-1, -1, P))
        cos = F.cosine_similarity(centre_f.unsqueeze(2), pix_f, dim=-1)  # (B', N, P)
        s = torch.where(valid, torch.sigmoid(self.beta + self.alpha * cos), torch.full_like(cos, -1.0))
        # hard assignment: every pixel keeps the most similar centre of its region
        pixel_id = region[..., None] * P + torch.arange(P, device=s.device)  # (B', N, P) global pixel index
        best = s.new_full((s.shape[0], Hr * Wr * P), -1.0)
        best = best.scatter_reduce(1, pixel_id.flatten(1), s.detach().flatten(1), reduce="amax")
        assigned = valid & (s >= torch.gather(best, 1, pixel_id.flatten(1)).view_as(s))
        weight = s * assigned  # (B', N, P)
        fused = ((weight.unsqueeze(-1) * pix_v).sum(2) + centre_v) / (weight.sum(2, keepdim=True) + 1.0)
        fused = self.proj(fused).view(B, Nc, N, C)
        return _camera_mean(fused, in_view)
