"""The DVLO4D network (Section III): one frame pair and the memory in, the poses of every level,
the temporally refined pose and the new memory out (docs/INTERFACES.md).

Two entry points share one code path:

* ``forward(prev, cur, memory)`` encodes both frames (:class:`FrameInputs`) and estimates the
  pose of the pair;
* ``encode(frame)`` encodes one frame (point encoder, image
  pyramid, SQF at every level; both frames use the same weights and the same fused features, so
  a frame's encoding serves as "current" in one pair and "previous" in the next), and
  ``estimate(enc_prev, enc_cur, memory)`` runs the cost volumes, the refinement and the TIU.
  A training loop encodes each of the T_s + 1 frames of a sub-clip once and calls ``estimate``
  per pair.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from dvlo4d.model.config import ModelConfig
from dvlo4d.model.cost_volume import AttentiveCostVolume
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.fusion import LevelFusion, local_fusion
from dvlo4d.model.grouping import valid_points
from dvlo4d.model.image_encoder import ImageEncoder
from dvlo4d.model.layers import maybe_checkpoint, rename_legacy_keys
from dvlo4d.model.memory import MemoryState
from dvlo4d.model.photometric import PhotometricTarget
from dvlo4d.model.point_encoder import PointEncoder, SetConv
from dvlo4d.model.point_to_plane import PlaneTarget, PointToPlanePoseSolver
from dvlo4d.model.pose_solver import ProcrustesPoseSolver
from dvlo4d.model.refinement import (
    CoarseEmbedding,
    EmbeddingUpsampler,
    LevelState,
    PoseHead,
    RefinementLevel,
    level_fov,
)
from dvlo4d.model.temporal import TemporalInteraction, TemporalUpdate


@dataclass
class FrameEncoding:
    """One frame's multi-level (fused) features.

    xyz: per level l0..l(L-1), (B, H_l, W_l, 3) points of the level grid (zeros = empty).
    features: per level, (B, H_l, W_l, C_l).
    input_xyz: (B, H, W, 3) the input grid (``model.fine_cost_target: input`` searches it).
    camera: the frame's images as encoded (:class:`FrameInputs` with its grid) when the network
        fuses the camera, for the photometric terms (``model.photometric_weight``); else None.
    """

    xyz: list[torch.Tensor]
    features: list[torch.Tensor]
    input_xyz: torch.Tensor
    camera: FrameInputs | None = None

    @property
    def input_rows(self) -> int:
        """H of the input grid (the level grids' vertical FOV derives from it)."""
        return self.input_xyz.shape[1]

    def input_level(self, stride: tuple[int, int] | list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """The input grid (B, H, W, 3) with the level-0 feature of each pixel's cell (B, H, W, C0):
        level-0 point (h, w) is input pixel (h * s_H, w * s_W), its cell the s_H x s_W block there."""
        H, W = self.input_xyz.shape[1:3]
        f0 = self.features[0].repeat_interleave(stride[0], 1).repeat_interleave(stride[1], 2)[:, :H, :W]
        return self.input_xyz, f0 * valid_points(self.input_xyz).unsqueeze(-1)


@dataclass
class DVLO4DOutput:
    """Poses map points of the current frame into the previous frame.

    q, t: per level, coarsest first (l3, l2, l1, l0): (B, 4) unit quaternions, (B, 3).
    q_re, t_re: (B, 4), (B, 3) after the Temporal Update (``q[-1]``, ``t[-1]`` with TIU off).
    e_ego: (B, D) the ego feature pushed into the MFB.
    memory: the memory after this pair.
    """

    q: list[torch.Tensor]
    t: list[torch.Tensor]
    q_re: torch.Tensor
    t_re: torch.Tensor
    e_ego: torch.Tensor
    memory: MemoryState


class FrameEncoder(nn.Module):
    """Point encoder interleaved with fusion (SQF, or a Table VII alternative): level l's fused
    features feed level l+1's set conv (DVLO's order, IRMVLab/DVLO)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.points = PointEncoder(
            strides=cfg.strides,
            channels=cfg.channels,
            hidden=cfg.sa_hidden,
            windows=cfg.sa_windows,
            ks=cfg.sa_k,
            radii=cfg.sa_radius,
            wrap=cfg.wrap_azimuth,
        )
        self.fuses = cfg.fusion != "none"
        if self.fuses:
            self.image = ImageEncoder(cfg.image_channels, cfg.image_strides)
            self.fusion = nn.ModuleList(
                LevelFusion(
                    local=local_fusion(
                        cfg.fusion,
                        channels=c,
                        image_channels=ci,
                        cameras=cfg.num_cameras,
                        heads=cfg.sqf_heads,
                        points=cfg.sqf_points,
                        window=cfg.fusion_window,
                        region=cfg.cluster_region,
                    ),
                    channels=c,
                    max_depth=cfg.fusion_max_depth,
                )
                for c, ci in zip(cfg.channels, cfg.image_channels)
            )

    def _level(
        self,
        l: int,
        xyz: torch.Tensor,
        features: torch.Tensor | None,
        image_features: torch.Tensor | None,
        lidar_to_image: torch.Tensor | None,
        image_size: torch.Tensor | None,
        padded_hw: tuple[int, int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Set conv of level l on the level below (B, H, W, 3/C), then SQF with image level l."""
        xyz_l, feat_l = self.points[l](xyz, features)
        if self.fuses:
            feat_l = self.fusion[l](feat_l, xyz_l, image_features, lidar_to_image, image_size, padded_hw)
        return xyz_l, feat_l

    def forward(self, frame: FrameInputs) -> FrameEncoding:
        """The frame's multi-level features; its images are ignored (may be None) when fusion is "none"."""
        grid, image, lidar_to_image, image_size = frame.grid, frame.image, frame.lidar_to_image, frame.image_size
        B = grid.shape[0]
        xyz = input_xyz = grid.permute(0, 2, 3, 1)  # (B, H, W, 3)
        features = None
        image_levels: list[torch.Tensor | None] = [None] * self.cfg.num_levels
        padded_hw = (0, 0)
        if self.fuses:
            if not frame.has_images:
                raise ValueError(f"fusion={self.cfg.fusion!r} needs image, lidar_to_image and image_size")
            Nc, _, h, w = image.shape[1:]
            padded_hw = (h, w)
            pyramid = maybe_checkpoint(self.image, image.flatten(0, 1), enabled=self.cfg.activation_checkpointing)
            image_levels = [f.unflatten(0, (B, Nc)) for f in pyramid]  # (B, N_c, C_l, h_l, w_l)
        xyzs, feats = [], []
        for l in range(self.cfg.num_levels):
            xyz, features = maybe_checkpoint(
                self._level,
                l,
                xyz,
                features,
                image_levels[l],
                lidar_to_image,
                image_size,
                padded_hw,
                enabled=self.cfg.activation_checkpointing,
            )
            xyzs.append(xyz)
            feats.append(features)
        return FrameEncoding(xyzs, feats, input_xyz, frame if self.fuses else None)


def _legacy_keys_hook(state_dict: dict, prefix: str, *args: Any) -> None:
    """Load checkpoints written before the current parameter names (:func:`rename_legacy_keys`)."""
    rename_legacy_keys(state_dict, prefix)


class DVLO4D(nn.Module):
    """DVLO4D: encoders, Sparse Query Fusion (or a Table VII fusion), iterative pose estimation
    and TIU."""

    def __init__(self, cfg: ModelConfig | Mapping[str, Any]) -> None:
        """``cfg``: a :class:`ModelConfig`, the ``model`` node of :func:`dvlo4d.config.load_config`
        or a plain mapping of its fields (validated)."""
        super().__init__()
        cfg = ModelConfig.from_any(cfg)
        self.cfg = cfg
        L, D, hid = cfg.num_levels, cfg.cost_dim, cfg.cost_hidden
        identity = cfg.pose_init == "identity"
        self.fine_input_target = cfg.fine_cost_target == "input"
        self.encoder = FrameEncoder(cfg)

        solves = cfg.pose_solver == "procrustes"  # soft correspondences from the cost volumes

        def cost_volume(
            level: int, window: list[int], k: int, target_stride: list[int] = (1, 1), correspondences: bool = False
        ) -> AttentiveCostVolume:
            c = cfg.channels[level]
            return AttentiveCostVolume(
                channels1=c,
                channels2=c,
                dim=D,
                hidden=hid,
                query_window=window,
                query_k=k,
                query_radius=cfg.cost_query_radius,
                patch_window=cfg.cost_patch_window,
                patch_k=cfg.cost_patch_k,
                patch_radius=cfg.cost_radius[level],
                wrap=cfg.wrap_azimuth,
                target_stride=target_stride,
                correspondences=correspondences,
            )

        def refinement_cost_volume(level: int) -> AttentiveCostVolume:
            if level == 0 and self.fine_input_target:
                return cost_volume(0, cfg.fine_cost_window, cfg.cost_k, cfg.strides[0], correspondences=solves)
            return cost_volume(level, cfg.cost_windows[level], cfg.cost_k, correspondences=solves)

        def upsampler(level: int) -> EmbeddingUpsampler:
            return EmbeddingUpsampler(
                dense_channels=cfg.channels[level],
                coarse_channels=D,
                dim=D,
                hidden=hid,
                stride=cfg.strides[level + 1],
                window=cfg.up_window,
                k=cfg.up_k,
                radius=cfg.up_radius[level],
                wrap=cfg.wrap_azimuth,
            )

        def pose_head() -> PoseHead:
            return PoseHead(dim=D, hidden=cfg.head_hidden, dropout=cfg.head_dropout, identity_init=identity)

        def pose_solver(level: int) -> ProcrustesPoseSolver | PointToPlanePoseSolver | None:
            if cfg.pose_solver == "procrustes":
                return ProcrustesPoseSolver(dim=D, damping=cfg.solver_damping, iterations=cfg.solver_iterations)
            if cfg.pose_solver == "point_to_plane":
                return PointToPlanePoseSolver(
                    dim=D,
                    damping=cfg.solver_damping,
                    iterations=cfg.solver_iterations,
                    gate=cfg.solver_gate,
                    window=cfg.solver_window,
                    normal_window=cfg.solver_normal_window,
                    photometric_stride=cfg.photometric_stride(level),
                )
            return None

        pool = SetConv(
            in_channels=D,
            widths=[hid, D, D],
            stride=cfg.strides[L - 1],
            window=cfg.sa_windows[L - 1],
            k=cfg.sa_k[L - 1],
            radius=cfg.sa_radius[L - 1],
            wrap=cfg.wrap_azimuth,
        )
        self.coarse = CoarseEmbedding(
            coarse_channels=cfg.channels[L - 1],
            dim=D,
            hidden=hid,
            cost_volume=cost_volume(L - 2, cfg.cost_init_window, cfg.cost_init_k),
            pool=pool,
        )
        # refinement levels, coarsest first: L-2, ..., 0
        self.refine = nn.ModuleList(
            RefinementLevel(
                channels=cfg.channels[l],
                dim=D,
                hidden=hid,
                cost_volume=refinement_cost_volume(l),
                up_embedding=upsampler(l),
                up_mask=upsampler(l),
                head=pose_head() if cfg.pose_solver == "regression" or cfg.solver_prior == "head" else None,
                solver=pose_solver(l),
            )
            for l in reversed(range(L - 1))
        )
        if cfg.use_tiu:
            self.interaction = TemporalInteraction(
                feature_dim=D,
                dim=cfg.tiu_dim,
                heads=cfg.tiu_heads,
                hidden=cfg.tiu_hidden,
                history_len=cfg.history_len,
                identity_init=identity,
                activation=cfg.tiu_activation,
            )
            self.update = TemporalUpdate(
                dim=cfg.tiu_dim,
                hidden=cfg.tiu_hidden,
                mode=cfg.tiu_update,
                identity_init=identity,
                activation=cfg.tiu_activation,
            )
        else:
            self.coarse_head = pose_head()
        self._register_load_state_dict_pre_hook(_legacy_keys_hook)

    def init_memory(self, batch_size: int, device: torch.device | str | None = None) -> MemoryState:
        """Empty MFB and MPB (zeros, all invalid) for ``batch_size`` sequences."""
        return MemoryState.empty(batch_size, self.cfg.history_len, self.cfg.cost_dim, device)

    def encode(self, frame: FrameInputs) -> FrameEncoding:
        """Encode one frame (point encoder, image pyramid, SQF at every level)."""
        return self.encoder(frame)

    def _level_fov(self, enc: FrameEncoding, level: int) -> tuple[float, float]:
        row_stride = math.prod(s[0] for s in self.cfg.strides[: level + 1])
        rows = enc.xyz[level].shape[1]
        return level_fov(self.cfg.fov_up_deg, self.cfg.fov_down_deg, enc.input_rows, row_stride, rows)

    def _photometric_target(self, prev: FrameEncoding, cur: FrameEncoding) -> PhotometricTarget | None:
        """The camera's terms of the pair (:mod:`dvlo4d.model.photometric`): the current frame's
        input points and both frames' images; None when ``model.photometric_weight`` is 0 or the
        network does not fuse the camera (``model.fusion: none`` is LiDAR only)."""
        if self.cfg.photometric_weight <= 0 or cur.camera is None or prev.camera is None:
            return None
        B = cur.input_xyz.shape[0]
        return PhotometricTarget(
            cur.input_xyz.reshape(B, -1, 3),
            (cur.camera.image, cur.camera.lidar_to_image),
            (prev.camera.image, prev.camera.lidar_to_image),
            cur.camera.image_size,
            weight=self.cfg.photometric_weight,
            kernel=self.cfg.photometric_kernel,
            threshold=self.cfg.photometric_threshold,
        )

    def estimate(self, prev: FrameEncoding, cur: FrameEncoding, memory: MemoryState) -> DVLO4DOutput:
        """Pose of the pair (previous, current) from the two encodings and the memory."""
        if memory.history_len != self.cfg.history_len:
            raise ValueError(f"memory holds {memory.history_len} frames, the model T_h={self.cfg.history_len}")
        L = self.cfg.num_levels
        ckpt = self.cfg.activation_checkpointing
        f1 = list(zip(cur.xyz, cur.features))  # frame 1 = current
        f2 = list(zip(prev.xyz, prev.features))  # frame 2 = previous
        if self.fine_input_target:
            f2[0] = prev.input_level(self.cfg.strides[0])  # (B, H, W, 3), (B, H, W, C0)
        embedding, mask, e_ego = maybe_checkpoint(self.coarse, f1[L - 2], f2[L - 2], f1[L - 1], enabled=ckpt)
        if self.cfg.use_tiu:
            q_enc, t_enc = self.interaction.encode_history(memory)
            q, t = self.interaction(e_ego, memory, q_enc, t_enc)
        else:
            q, t = self.coarse_head(e_ego)
        qs, ts = [q], [t]
        state = LevelState(cur.xyz[L - 1], embedding, mask, q, t)  # un-warped grid: the whole pose is pending
        planes = PlaneTarget(prev.input_xyz, (self.cfg.fov_up_deg, self.cfg.fov_down_deg))
        camera = self._photometric_target(prev, cur)
        for step, level in zip(self.refine, reversed(range(L - 1))):
            q, t, state = maybe_checkpoint(
                step, f1[level], f2[level], state, q, t, self._level_fov(cur, level), planes, camera, enabled=ckpt
            )
            qs.append(q)
            ts.append(t)
        if self.cfg.use_tiu:
            q_re, t_re = self.update(q, t, q_enc, t_enc, has_history=memory.poses.valid.any(-1))
        else:
            q_re, t_re = q, t
        return DVLO4DOutput(qs, ts, q_re, t_re, e_ego, memory.push(e_ego, q_re, t_re))

    def forward(self, prev: FrameInputs, cur: FrameInputs, memory: MemoryState) -> DVLO4DOutput:
        """One frame pair (docs/INTERFACES.md): the previous and the current frame, and the memory."""
        return self.estimate(self.encode(prev), self.encode(cur), memory)
