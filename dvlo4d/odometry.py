"""Online odometry: feed scans and images one at a time, get the accumulated pose.

    odo = Odometry.from_checkpoint("runs/tiny/checkpoints/last.ckpt", device="cuda")
    for scan, image in sensor_stream:            # scan (N, 4) float32, image uint8 RGB
        pose = odo.step(scan, image, calib)      # (4, 4) LiDAR pose in the first frame
                                                 # (N_c cameras: a list of images, (N_c, 3, 4) calib)
    odo.trajectory                               # (T, 4, 4), one pose per step

The memory banks stay between calls (the Temporal Interaction and Update module sees the last
T_h frames), exactly as ``dvlo4d evaluate`` runs a sequence, so both give the same numbers.

Input conventions, checked on every call (a ``ValueError`` that says what is wrong):

* scan: a float32 or float64 array (N, 3) of x, y, z metres or (N, 4) with the intensity, in
  the LiDAR frame. Points with a NaN or Inf value are dropped with a warning that counts them.
  A scan left with no point inside ``data.crop_radius`` (empty, all NaN, all far away) has no
  estimate: ``step`` raises :class:`NoEstimateError` and the odometry is unchanged, so the
  caller may skip the frame (the next one is paired with the last good frame).
* image: uint8 RGB (H, W, 3), values 0..255, one per camera in the calib's order. Float,
  channel-first (3, H, W), grayscale and RGBA arrays are refused. A camera's images keep one
  size, and its calibration must belong to that size: the principal point of the projection
  must lie in the middle of the image (a calibration for an image twice or half as large, or
  a resized image with the original calibration, fails this).

Threads and progress: on a CPU the odometry sets torch's threads by the rule of
:mod:`dvlo4d.runtime.threads` (one frame at a time: one thread for a tiny model, which is 5-10x faster
than torch's default on a busy machine) unless the caller lowered torch's thread count before;
``threads=N`` sets N, ``threads=0`` applies the rule in any case. ``progress=True`` prints a line every ~10 s (frames, frames/s); the default
None does so when stderr is a terminal (an interactive session), never in a pipe.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import torch

from dvlo4d.data.kitti import KittiCalib
from dvlo4d.data.shards import RawClip
from dvlo4d.data.transforms import ClipTransform, scaled_size
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.predict import WithNetwork, chunk_memory, predicted_pose

Calib = KittiCalib | np.ndarray  # KittiCalib, or (3, 4) / (N_c, 3, 4) LiDAR -> image projections

SCAN_DTYPES = (np.float32, np.float64)
# where the principal point of a camera may lie, as a fraction of the image width / height
PRINCIPAL_POINT_RANGE = (0.3, 0.7)


class NoEstimateError(ValueError):
    """A frame that gives no motion estimate (no usable LiDAR point); the odometry is unchanged."""


def scan_points(scan: np.ndarray) -> np.ndarray:
    """The finite points of a scan as float32 (M, 4) (intensity 0 for an (N, 3) scan); NaN/Inf
    rows are dropped with a warning. Raises ``ValueError`` for a wrong dtype or shape and
    :class:`NoEstimateError` when no finite point is left."""
    if not isinstance(scan, np.ndarray):
        raise ValueError(f"scan must be a numpy array (N, 3) or (N, 4), got {type(scan).__name__}")
    if scan.dtype not in SCAN_DTYPES:
        raise ValueError(
            f"scan dtype {scan.dtype}: pass float32 (or float64) x, y, z metres; integer or other "
            f"dtypes are not read as coordinates"
        )
    if scan.ndim != 2 or scan.shape[1] not in (3, 4):
        hint = " (a flat buffer? reshape it: scan.reshape(-1, 4))" if scan.ndim == 1 else ""
        raise ValueError(f"scan must be (N, 3) x, y, z or (N, 4) x, y, z, intensity, got shape {scan.shape}{hint}")
    finite = np.isfinite(scan).all(axis=1)
    dropped = int(len(scan) - finite.sum())
    if dropped == len(scan):
        raise NoEstimateError(
            f"scan has no finite point ({len(scan)} given): no motion can be estimated; "
            f"skip this frame (the odometry state is unchanged)"
        )
    if dropped:
        warnings.warn(
            f"{dropped} of {len(scan)} scan points have NaN/Inf values and were dropped", RuntimeWarning, stacklevel=3
        )
    pts = scan[finite].astype(np.float32)
    return pts if pts.shape[1] == 4 else np.concatenate([pts, np.zeros_like(pts[:, :1])], axis=1)


def check_image(image: np.ndarray, camera: int) -> np.ndarray:
    """``image`` if it is uint8 RGB (H, W, 3); else a ``ValueError`` saying what it is."""
    where = f"image of camera {camera}"
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{where} must be a numpy uint8 (H, W, 3) RGB array, got {type(image).__name__}")
    shape = image.shape
    if image.ndim == 3 and shape[0] in (1, 3) and shape[2] not in (1, 3, 4):
        raise ValueError(f"{where} has shape {shape}: channel-first; pass (H, W, 3), e.g. image.transpose(1, 2, 0)")
    if image.ndim == 2 or (image.ndim == 3 and shape[2] == 1):
        raise ValueError(
            f"{where} has shape {shape}: grayscale; the model takes RGB (H, W, 3) "
            f"(e.g. np.repeat(gray.reshape(H, W, 1), 3, axis=2))"
        )
    if image.ndim != 3 or shape[2] != 3:
        hint = " (RGBA? drop the alpha channel: image[..., :3])" if image.ndim == 3 and shape[2] == 4 else ""
        raise ValueError(f"{where} has shape {shape}: expected (H, W, 3) RGB{hint}")
    if image.dtype != np.uint8:
        scale = ""
        if np.issubdtype(image.dtype, np.floating) and image.size and 0 <= np.nanmin(image) <= np.nanmax(image) <= 1:
            scale = " (its values are 0..1: (image * 255).round().astype(np.uint8))"
        raise ValueError(f"{where} has dtype {image.dtype}: pass uint8 RGB with values 0..255{scale}")
    return image


def principal_point(P: np.ndarray) -> np.ndarray:
    """(u, v) where the optical axis of the camera of the (3, 4) projection ``P`` meets its image."""
    M = P[:, :3]
    det = np.linalg.det(M)
    if not np.isfinite(det) or abs(det) < 1e-12:
        raise ValueError(f"calib is not a camera projection (singular 3 x 3 part): {P.tolist()}")
    centre = -np.linalg.solve(M, P[:, 3])
    axis = M[2] * np.sign(det)  # the viewing direction: points ahead of the camera have depth > 0
    uvw = P @ np.append(centre + axis / np.linalg.norm(axis), 1.0)
    return uvw[:2] / uvw[2]


def check_calib_fits(P: np.ndarray, hw: tuple[int, int], camera: int) -> None:
    """The calibration of camera ``camera`` belongs to images of ``hw`` (its principal point lies
    in :data:`PRINCIPAL_POINT_RANGE` of the image)."""
    u, v = principal_point(P)
    h, w = hw
    lo, hi = PRINCIPAL_POINT_RANGE
    if not (lo * w <= u <= hi * w and lo * h <= v <= hi * h):
        raise ValueError(
            f"camera {camera}: the calib's principal point ({u:.1f}, {v:.1f}) is not near the middle of "
            f"the {h} x {w} image: the calibration belongs to an image of another size (resized or "
            f"cropped images need their own projection)"
        )


class Odometry:
    """Stateful LiDAR-camera odometry around a trained network (:class:`~dvlo4d.model.predict.TrainedNetwork`, or the LightningModule) (input conventions:
    the module docstring)."""

    def __init__(
        self, module: WithNetwork, calib: Calib | None = None, threads: int | None = None, progress: bool | None = None
    ):
        self.module = module
        module.net.eval()
        self.threads = None
        if self.device.type == "cpu":  # the process's threads and C allocator, as a dvlo4d command sets them
            from dvlo4d.runtime.allocator import retain_freed_memory
            from dvlo4d.runtime.threads import use_threads

            self.threads = use_threads(module.cfg.data, 1, threads, cameras=int(module.cfg.model.num_cameras))
            retain_freed_memory()
        from dvlo4d.runtime.progress import Ticker, is_terminal

        self._ticker = (
            Ticker("[odometry]", None, "frames") if (is_terminal() if progress is None else progress) else None
        )
        self.transform = dataclasses.replace(
            ClipTransform.from_config(module.cfg.data, module.cfg.run.seed), frame_step=1, lidar_noise_sigma=0.0
        )
        self.calib = calib
        self.reset()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str | torch.device = "cpu",
        calib: Calib | None = None,
        trust_checkpoint: bool = False,
        threads: int | None = None,
        progress: bool | None = None,
    ) -> Odometry:
        """The odometry of a ``dvlo4d fit`` checkpoint. A file that needs full unpickling (it could
        run code) is refused unless ``trust_checkpoint=True`` (:mod:`dvlo4d.checkpoint`).
        ``threads``, ``progress``: the module docstring."""
        from dvlo4d.checkpoint import load_trained

        return cls(load_trained(path, device, trust_checkpoint, "trust_checkpoint=True"), calib, threads, progress)

    @property
    def device(self) -> torch.device:
        return next(self.module.net.parameters()).device

    def reset(self) -> None:
        """Forget the past: empty memory banks, the next frame becomes the origin."""
        self._memory = None  # the memory banks, emptied at the next (first) frame
        self._previous = None  # encoding of the previous frame
        self._poses: list[np.ndarray] = []
        self._image_sizes: list[tuple[int, int]] | None = None  # per camera, from the first frame

    @property
    def trajectory(self) -> np.ndarray:
        """(T, 4, 4) float64 LiDAR poses of every frame seen, the first one the identity."""
        return np.stack(self._poses) if self._poses else np.zeros((0, 4, 4))

    def _lidar_to_image(self, calib: Calib | None) -> np.ndarray:
        """(N_c, 3, 4) projections of ``calib``, else of the one given before."""
        calib = calib if calib is not None else self.calib
        if calib is None:
            raise ValueError("Odometry.step needs a calib (KittiCalib or (N_c, 3, 4) projections) once")
        P = calib.lidar_to_image2 if isinstance(calib, KittiCalib) else np.asarray(calib, np.float64)
        if P.shape[-2:] != (3, 4):
            raise ValueError(f"calib must be (3, 4) or (N_c, 3, 4) LiDAR -> image projections, got {P.shape}")
        P = P.reshape(-1, 3, 4)
        if len(P) != self.module.cfg.model.num_cameras:
            raise ValueError(f"calib has {len(P)} camera(s), the model {self.module.cfg.model.num_cameras}")
        if not np.all(np.isfinite(P)):
            raise ValueError("calib has NaN/Inf entries")
        return P

    def _check_images(self, images: list[np.ndarray], P: np.ndarray) -> None:
        """Each camera's image is uint8 RGB, fits the model's padded input, keeps the size of the
        first frame and matches its calibration."""
        if len(images) != len(P):
            raise ValueError(f"{len(images)} image(s) for {len(P)} camera(s) of the calib")
        sizes = [check_image(im, k).shape[:2] for k, im in enumerate(images)]
        if self._image_sizes is not None and sizes != self._image_sizes:
            raise ValueError(
                f"image size(s) {sizes} differ from the first frame's {self._image_sizes}; the "
                f"calibration belongs to one size (call reset() for another camera setup)"
            )
        t = self.transform
        for k, hw in enumerate(sizes):
            scaled = scaled_size(hw, t.image_scale)
            if scaled[0] > t.image_h or scaled[1] > t.image_w:
                raise ValueError(
                    f"image of camera {k} is {hw[0]} x {hw[1]} ({scaled[0]} x {scaled[1]} after "
                    f"data.image_scale={t.image_scale:g}), larger than the model's {t.image_h} x "
                    f"{t.image_w} input (data.image_h / image_w of the checkpoint)"
                )
            check_calib_fits(P[k], hw, k)

    def _encode(self, scan: np.ndarray, images: list[np.ndarray], calib: Calib | None):
        """The network's encoding of one frame, preprocessed by the same transform as
        ``dvlo4d evaluate`` (range crop, projection, image scale and padding), after the input
        checks of the module docstring."""
        pts = scan_points(scan)
        P = self._lidar_to_image(calib)
        self._check_images(images, P)
        raw = RawClip("online", "online", np.zeros(1, np.int64), [pts], [images], None, P, np.eye(4))
        x = self.transform(raw)
        if not torch.any(x["grids"] != 0):
            raise NoEstimateError(
                f"no point of the scan ({len(pts)} finite) lies within data.crop_radius="
                f"{self.transform.crop_radius:g} m: no motion can be estimated; skip this frame "
                f"(the odometry state is unchanged)"
            )
        d = self.device
        return self.module.net.encode(
            FrameInputs(x["grids"][:1], x["images"][:1], x["lidar_to_image"][:1], x["image_size"][None]).to(d)
        )

    @torch.no_grad()
    def step(self, scan: np.ndarray, image: np.ndarray | list[np.ndarray], calib: Calib | None = None) -> np.ndarray:
        """Add a frame (scan (N, 4) or (N, 3) float32 LiDAR points; image uint8 RGB (H, W, 3), or
        a list of N_c images in the calib's camera order) and return its accumulated (4, 4) LiDAR
        pose relative to the first frame. Bad input raises ``ValueError`` (a frame without usable
        points :class:`NoEstimateError`) before any state changes."""
        images = list(image) if isinstance(image, (list, tuple)) else [image]
        frame = self._encode(scan, images, calib)
        self.calib = calib if calib is not None else self.calib  # kept for the following frames
        if self._previous is None:
            pose = np.eye(4)
            self._image_sizes = [im.shape[:2] for im in images]
            self._memory = chunk_memory(self.module.net, self._memory, True, 1, self.device)  # a clip's first frame
        else:
            out = self.module.net.estimate(self._previous, frame, self._memory)
            self._memory = out.memory
            pose = self._poses[-1] @ predicted_pose(out)[0].double().cpu().numpy()
        self._previous = frame
        self._poses.append(pose)
        if self._ticker is not None:
            self._ticker.update(1)
        return pose
