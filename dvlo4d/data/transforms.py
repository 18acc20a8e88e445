"""Per-clip transforms: 5 Hz frame skipping, LiDAR noise, augmentation, range crop, projection
to the cylindrical grid, image normalisation/padding, and collation into the batch contract of
``docs/INTERFACES.md``.

Order per frame t of a clip (after frame skipping): Gaussian noise on the raw xyz (a sensor
effect, so before anything else) -> augmentation ``A_t`` -> horizontal range crop (so the grid
never holds a point beyond the crop radius, whatever the augmentation did) -> projection to the
grid (nearest point per pixel).

Augmentation (EfficientLO-Net, IRMVLab/EfficientLO-Net, generalised to clips): the reference
augments ONE of the two frames of a pair. In a clip every frame belongs to two pairs, so we
draw an independent ``A_t`` per frame: the identity with probability ``1 - aug_prob`` (0.5),
else the EfficientLO-Net distribution (roll/pitch ``clip(0.01 n, +-0.02) pi/4``, yaw
``clip(0.05 n, +-0.1) pi/4``, ``R = Rx Ry Rz``; translation ``clip(0.5 n, +-1)``,
``clip(0.1 n, +-0.2)``, ``clip(0.05 n, +-0.15)`` m). Frame t's points become ``A_t p``, so the
target of pair (t-1, t) becomes ``A_{t-1} @ T_rel @ inv(A_t)`` and the frame's projection into
the camera ``P2 @ Tr @ inv(A_t)``. For a single pair with one side the identity this is exactly
the reference's ``A T`` / ``T inv(A)``.

That per-frame draw makes the pair targets of a clip anti-correlated noise (on a constant 1 m per
frame straight, the targets' forward component has std 0.44 m and lag-1 correlation -0.62),
while at test time the motion history is smooth: the Memory Pose Bank is trained on a history it
never meets. ``aug_per="clip"`` (ours) draws ONE ``A`` per clip (identity with probability
``1 - aug_prob``), every frame's points become ``A p`` and every target ``A @ T_rel @ inv(A)``:
the clip is seen from a slightly displaced and tilted sensor, its history as smooth as recorded.

Time reversal (``data.reverse_prob``, ours; 0 = the paper): a training clip is played backwards
with this probability, its pair poses inverted. A network that estimates motion from what one
frame looks like (a street -> its usual speed) instead of from the pair cannot fit a clip and its
reverse at once; the demo's short CPU runs learned exactly that shortcut without it (the same scan
twice gave 0.7-0.9 m of forward motion, a reversed clip forward motion too).

Randomness: every draw comes from a generator seeded with ``(seed, epoch, stream, frame
index, purpose)`` where the stream is the clip key (training) or the sequence id (evaluation),
so a clip is transformed identically whatever the worker count, the rank layout or the resume
point, and a frame shared by two evaluation chunks gets the same noise in both. Evaluation uses
epoch 0, so every validation run sees the same noise (comparable metrics); it never augments.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from dvlo4d.data.clip_batch import TENSOR_FIELDS, ClipBatch, ReadReport
from dvlo4d.data.shards import RawClip
from dvlo4d.errors import ConfigError
from dvlo4d.geometry import se3_inverse
from dvlo4d.projection import project_to_grid

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
_AUG, _NOISE, _REVERSE, _AUG_CLIP = 0, 1, 2, 3  # purposes of the generators


def stream_id(name: str) -> int:
    """A stable 64-bit integer of a string (Python's ``hash`` is salted per process)."""
    return int.from_bytes(hashlib.blake2b(name.encode(), digest_size=8).digest(), "little")


def frame_rng(seed: int, epoch: int, stream: str, frame: int, purpose: int) -> np.random.Generator:
    """The generator of one random draw: a pure function of its arguments."""
    return np.random.default_rng([seed & 0xFFFFFFFF, epoch, stream_id(stream), frame, purpose])


# ----------------------------------------------------------------------------- geometry


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def efficientlo_augmentation(rng: np.random.Generator) -> np.ndarray:
    """One draw of EfficientLO-Net's ``aug_matrix`` (4, 4) float64 (LiDAR frame)."""
    sigma = np.array([0.01, 0.01, 0.05])
    bound = np.array([0.02, 0.02, 0.1])
    roll, pitch, yaw = np.clip(sigma * rng.standard_normal(3), -bound, bound) * (np.pi / 4)
    t = np.clip(
        np.array([0.5, 0.1, 0.05]) * rng.standard_normal(3), -np.array([1.0, 0.2, 0.15]), np.array([1.0, 0.2, 0.15])
    )
    A = np.eye(4)
    A[:3, :3] = _rot(0, roll) @ _rot(1, pitch) @ _rot(2, yaw)
    A[:3, 3] = t
    return A


def apply_transform(A: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """``A p`` for points (N, 3) -> float32 (N, 3); a new array even for the identity."""
    xyz = np.asarray(xyz, np.float32)
    if np.array_equal(A, np.eye(4)):
        return xyz.copy()
    R, t = A[:3, :3].astype(np.float32), A[:3, 3].astype(np.float32)
    out = np.empty_like(xyz)
    for i in range(3):  # explicit rows, not BLAS: no thread oversubscription inside loader workers
        out[:, i] = xyz[:, 0] * R[i, 0] + xyz[:, 1] * R[i, 1] + xyz[:, 2] * R[i, 2] + t[i]
    return out


def augmented_targets(rel: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Targets (T, 4, 4) of pairs after augmenting frame t by ``A[t]`` (T+1, 4, 4):
    ``A_t @ T_rel_t @ inv(A_{t+1})``."""
    return A[:-1] @ rel @ se3_inverse(A[1:])


def subsample(raw: RawClip, step: int) -> RawClip:
    """Every ``step``-th frame from the first; pair poses composed (``T_{t-s,t} = prod T``).
    Trailing frames that do not complete a step are dropped."""
    if step == 1:
        return raw
    pairs = (len(raw) - 1) // step
    keep = np.arange(pairs + 1) * step
    rel = None
    if raw.rel_poses is not None:
        rel = np.zeros((pairs, 4, 4))
        for k in range(pairs):
            rel[k] = np.linalg.multi_dot(list(raw.rel_poses[k * step : (k + 1) * step]))
    return RawClip(
        raw.key,
        raw.sequence,
        raw.frame_index[keep],
        [raw.scans[i] for i in keep],
        [raw.images[i] for i in keep],
        rel,
        raw.lidar_to_image,
        raw.Tr,
    )


def reverse_clip(raw: RawClip) -> RawClip:
    """The clip played backwards: frames in reverse order; pair i of the result is the original
    pair F-2-i run the other way, so its pose is ``inv(rel[F-2-i])`` (a general inverse: poses
    read from KITTI's printed files are only nearly orthonormal)."""
    rel = None if raw.rel_poses is None else np.linalg.inv(raw.rel_poses[::-1])
    return RawClip(
        raw.key,
        raw.sequence,
        raw.frame_index[::-1].copy(),
        raw.scans[::-1],
        raw.images[::-1],
        rel,
        raw.lidar_to_image,
        raw.Tr,
    )


def range_crop(xyz: np.ndarray, radius: float) -> np.ndarray:
    """Points (N, 3) with horizontal range ``sqrt(x^2 + y^2) <= radius`` (no crop if radius <= 0)."""
    if radius <= 0:
        return xyz
    return xyz[np.einsum("ij,ij->i", xyz[:, :2], xyz[:, :2]) <= radius * radius]


def project_scan(xyz: np.ndarray, H: int, W: int, fov_up_deg: float, fov_down_deg: float) -> torch.Tensor:
    """Cylindrical grid (3, H, W) float32 of points (N, 3), nearest point per pixel."""
    grid, _ = project_to_grid(torch.from_numpy(np.ascontiguousarray(xyz))[None], H, W, fov_up_deg, fov_down_deg)
    return grid[0].permute(2, 0, 1).contiguous()


def scaled_size(hw: tuple[int, int], scale: float) -> tuple[int, int]:
    """(h, w) of an image of size ``hw`` resized by ``scale`` (rounded, at least 1 pixel)."""
    return max(1, round(hw[0] * scale)), max(1, round(hw[1] * scale))


def image_scale_matrix(hw: tuple[int, int], new_hw: tuple[int, int]) -> np.ndarray:
    """(3, 3) ``S`` with ``S @ P`` the projection into the image resized from ``hw`` to ``new_hw``
    (pixel centres at integer uv stay centres: ``u' = (u + 0.5) w'/w - 0.5``)."""
    sy, sx = new_hw[0] / hw[0], new_hw[1] / hw[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def resize_image(image: np.ndarray, scale: float) -> np.ndarray:
    """uint8 RGB resized by ``scale`` (area averaging when shrinking); ``scale == 1`` is a no-op."""
    if scale == 1.0:
        return image
    import cv2

    h, w = scaled_size(image.shape[:2], scale)
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)


def prepare_image(image: np.ndarray, h: int, w: int) -> torch.Tensor:
    """uint8 RGB (h0, w0, 3) -> float32 (3, h, w): /255, ImageNet-normalised, zero-padded
    (bottom/right, never resized). An image larger than (h, w) is a config error."""
    h0, w0 = image.shape[:2]
    if h0 > h or w0 > w:
        raise ConfigError(
            f"data.image_h/image_w = {h}x{w} is smaller than an image of {h0}x{w0}; "
            f"images are padded after data.image_scale, never resized to fit"
        )
    out = np.zeros((3, h, w), np.float32)
    scale, shift = 1.0 / (255.0 * IMAGENET_STD), IMAGENET_MEAN / IMAGENET_STD
    for c in range(3):  # (x / 255 - mean) / std, one channel plane at a time
        out[c, :h0, :w0] = image[:, :, c] * scale[c] - shift[c]
    return torch.from_numpy(out)


# ----------------------------------------------------------------------------- the clip transform


@dataclass(frozen=True, kw_only=True)
class ClipTransform:
    """Raw clip -> one sample of the batch contract (all but the batch dimension). The fields are
    the ``data`` keys of the same names (docs/CONFIG.md)."""

    grid_h: int
    grid_w: int
    fov_up_deg: float
    fov_down_deg: float
    crop_radius: float
    image_h: int
    image_w: int
    frame_step: int = 1
    lidar_noise_sigma: float = 0.0
    aug_prob: float = 0.5
    seed: int = 0
    image_scale: float = 1.0
    reverse_prob: float = 0.0
    aug_per: str = "frame"

    @classmethod
    def from_config(cls, cfg: Any, seed: int) -> ClipTransform:
        """From the ``data`` section of the composed config (validated there,
        :mod:`dvlo4d.config.checks`) or a ``DataConfig``."""
        return cls(seed=int(seed), **{f.name: getattr(cfg, f.name) for f in fields(cls) if f.name != "seed"})

    def augmentations(self, stream: str, frames: np.ndarray, epoch: int) -> np.ndarray:
        """(F, 4, 4) augmentations of the frames: one draw per frame, or with ``aug_per="clip"``
        one draw for the whole clip (identity with probability 1 - aug_prob)."""
        out = np.tile(np.eye(4), (len(frames), 1, 1))
        if self.aug_per == "clip":
            rng = frame_rng(self.seed, epoch, stream, 0, _AUG_CLIP)
            if rng.random() < self.aug_prob:
                out[:] = efficientlo_augmentation(rng)
            return out
        for t, f in enumerate(frames):
            rng = frame_rng(self.seed, epoch, stream, int(f), _AUG)
            if rng.random() < self.aug_prob:
                out[t] = efficientlo_augmentation(rng)
        return out

    def frame_points(self, scan: np.ndarray, A: np.ndarray, stream: str, frame: int, epoch: int) -> np.ndarray:
        """Noise, augmentation and range crop of one scan (N, 4) -> points (M, 3) float32."""
        xyz = scan[:, :3]
        if self.lidar_noise_sigma > 0:
            rng = frame_rng(self.seed, epoch, stream, frame, _NOISE)
            xyz = xyz + rng.normal(0.0, self.lidar_noise_sigma, xyz.shape).astype(np.float32)
        return range_crop(apply_transform(A, xyz), self.crop_radius)

    def cameras(self, clip: RawClip) -> tuple[list[list[np.ndarray]], np.ndarray, np.ndarray]:
        """Images (F x N_c, resized by ``image_scale``), projections (N_c, 3, 4) into them and the
        image sizes (N_c, 2) as (h, w); every frame of a camera must have one size."""
        sizes = []
        for k in range(clip.num_cameras):
            hw = {frame[k].shape[:2] for frame in clip.images}
            if len(hw) != 1:
                raise ConfigError(f"clip {clip.key}: camera {k} has images of different sizes {sorted(hw)}")
            sizes.append(hw.pop())
        new = [scaled_size(hw, self.image_scale) for hw in sizes]
        l2i = np.stack([image_scale_matrix(a, b) @ P for a, b, P in zip(sizes, new, clip.lidar_to_image)])
        images = [[resize_image(im, self.image_scale) for im in frame] for frame in clip.images]
        return images, l2i, np.array([[im.shape[0], im.shape[1]] for im in images[0]])

    def reversed(self, stream: str, epoch: int) -> bool:
        """Whether training clip ``stream`` is played backwards in ``epoch`` (``reverse_prob``)."""
        return self.reverse_prob > 0 and frame_rng(self.seed, epoch, stream, 0, _REVERSE).random() < self.reverse_prob

    def __call__(
        self, raw: RawClip, epoch: int = 0, augment: bool = False, stream: str | None = None, reverse: bool = False
    ) -> dict:
        """Sample dict: grids (F, 3, H, W), images (F, N_c, 3, h, w), lidar_to_image (F, N_c, 3, 4),
        image_size (N_c, 2), rel_poses (F-1, 4, 4) (NaN when unlabeled), frame_index (F,), key, sequence.
        ``reverse`` (training): the clip may be played backwards (``reverse_prob``)."""
        clip = subsample(raw, self.frame_step)
        stream = stream or clip.key
        if reverse and self.reversed(stream, epoch):
            clip = reverse_clip(clip)
        F = len(clip)
        A = self.augmentations(stream, clip.frame_index, epoch) if augment else np.tile(np.eye(4), (F, 1, 1))
        grids = torch.stack(
            [
                project_scan(
                    self.frame_points(s, A[t], stream, int(clip.frame_index[t]), epoch),
                    self.grid_h,
                    self.grid_w,
                    self.fov_up_deg,
                    self.fov_down_deg,
                )
                for t, s in enumerate(clip.scans)
            ]
        )
        frames, P, sizes = self.cameras(clip)
        images = torch.stack(
            [torch.stack([prepare_image(im, self.image_h, self.image_w) for im in frame]) for frame in frames]
        )  # (F, N_c, 3, h, w)
        l2i = P[None] @ se3_inverse(A)[:, None]  # (F, N_c, 3, 4): frame t's points are A_t p
        rel = np.full((F - 1, 4, 4), np.nan) if clip.rel_poses is None else augmented_targets(clip.rel_poses, A)
        return {
            "grids": grids,
            "images": images,
            "lidar_to_image": torch.from_numpy(l2i.astype(np.float32)),
            "image_size": torch.from_numpy(sizes.astype(np.int64)),
            "rel_poses": torch.from_numpy(rel.astype(np.float32)),
            "frame_index": torch.from_numpy(clip.frame_index.astype(np.int64)),
            "key": clip.key,
            "sequence": clip.sequence,
        }


def collate(samples: list[dict], sub_clip_len: int, read: ReadReport | None = None) -> ClipBatch:
    """Stack B samples (the transform's dicts) into a :class:`ClipBatch` (docs/INTERFACES.md),
    with what reading them met (``read``: nothing by default)."""
    return ClipBatch(
        **{k: torch.stack([s[k] for s in samples]) for k in TENSOR_FIELDS},
        keys=[s["key"] for s in samples],
        sequence=[s["sequence"] for s in samples],
        sub_clip_len=int(sub_clip_len),
        read=read if read is not None else ReadReport(),
    )
