"""The Argoverse-1 (v1.1) *tracking* layout: a reader of its logs and a writer of the same layout
(the files themselves: :mod:`dvlo4d.data.argoverse_files`).

Layout of one log folder ``SPLIT_DIR/LOG_ID/`` (argoverse-api, ``argoverse_tracking_loader.py``)::

    lidar/PC_<ts>.ply                         one 10 Hz sweep: x, y, z, intensity, laser_number
    poses/city_SE3_egovehicle_<ts>.json       {"rotation": [w, x, y, z], "translation": [x, y, z]}
    vehicle_calibration_info.json             intrinsics and vehicle_SE3_camera_ of every camera
    <camera>/<camera>_<ts>.jpg                30 Hz images of the 7 ring cameras (RING_CAMERAS)

``<ts>`` is an integer timestamp in nanoseconds. Split folders (``train1``..``train4`` or
``train``, ``val``, ``test``) sit under the dataset root, optionally inside ``argoverse-tracking/``.

Frames and conventions:

* Sweep points are in the **ego-vehicle frame**. argoverse-api's
  ``calibration.project_lidar_to_img`` applies ``camera_SE3_egovehicle`` to them directly, so
  the ego frame is this reader's LiDAR frame and ``lidar_to_reference`` is the identity; the poses
  are ``city_SE3_egovehicle`` (pose and calibration conventions:
  :mod:`dvlo4d.data.argoverse_files`).
* Each sweep is paired per camera with the image of nearest timestamp, as argoverse-api's
  ``SynchronizationDB`` does. Its ``get_closest_cam_channel_timestamp`` rejects a ring image more
  than half a camera period (16.7 ms) from the sweep; ``get_closest_lidar_timestamp`` allows
  51 ms (half a sweep period plus a 2 ms buffer). The default ``max_sync_offset_ms`` = 50 ms
  here is the looser of the two; pass 16.7 for the ring-camera rule.

Every malformed input raises :class:`dvlo4d.errors.DataFormatError` naming the file.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from dvlo4d.data.argoverse_files import (
    CALIB_KEY_PREFIX,
    CameraCalib,
    read_ply,
    read_pose,
    read_vehicle_calibration,
    write_ply,
    write_pose,
    write_vehicle_calibration,
)
from dvlo4d.data.kitti import read_image
from dvlo4d.errors import DataFormatError
from dvlo4d.geometry import relative_poses

RING_CAMERAS: tuple[str, ...] = (
    "ring_front_center",
    "ring_front_left",
    "ring_front_right",
    "ring_rear_left",
    "ring_rear_right",
    "ring_side_left",
    "ring_side_right",
)
CALIBRATION_FILE = "vehicle_calibration_info.json"
_SEQ_RE = re.compile(r"^[A-Za-z0-9-]+$")
_SWEEP_RE = re.compile(r"^PC_(\d+)\.ply$")

# ----------------------------------------------------------------------------- splits


def split_dirs(root: str | os.PathLike, split: str) -> list[Path]:
    """The folders of a split under ``root`` or ``root/argoverse-tracking``: ``"train"`` means
    every existing ``train1``..``train4`` and ``train``; any other name is one folder (``val``, ``test``)."""
    root = Path(root)
    names = [f"train{k}" for k in range(1, 5)] + ["train"] if split == "train" else [split]
    bases = (root, root / "argoverse-tracking")
    found = [base / n for base in bases for n in names if (base / n).is_dir()]
    if not found:
        raise DataFormatError(root, f"no {split!r} split folder ({', '.join(names)}) here or under argoverse-tracking/")
    return found


def list_logs(root: str | os.PathLike, split: str) -> list[Path]:
    """Log folders of a split, sorted by log id; this order defines the split's indices 00..NN."""
    logs: dict[str, Path] = {}
    for folder in split_dirs(root, split):
        for log in folder.iterdir():
            if not log.is_dir() or log.name.startswith("."):
                continue
            if log.name in logs:
                raise DataFormatError(log, f"log id also in {logs[log.name].parent}")
            logs[log.name] = log
    if not logs:
        raise DataFormatError(root, f"split {split!r} has no log folders")
    return [logs[k] for k in sorted(logs)]


# ----------------------------------------------------------------------------- logs


def _timestamped_files(folder: Path, pattern: re.Pattern[str]) -> tuple[np.ndarray, list[Path]]:
    """Files of ``folder`` whose name matches ``pattern`` (group 1: timestamp), sorted by time."""
    found = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := pattern.match(p.name)))
    return np.array([t for t, _ in found], dtype=np.int64), [p for _, p in found]


def _nearest(reference: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into sorted ``reference`` of the nearest value to each ``query`` (ties: the earlier)."""
    right = np.clip(np.searchsorted(reference, query), 0, len(reference) - 1)
    left = np.clip(right - 1, 0, len(reference) - 1)
    return np.where(np.abs(query - reference[left]) <= np.abs(reference[right] - query), left, right)


class ArgoverseLog:
    """One Argoverse-1 tracking log as a :class:`dvlo4d.data.sources.FrameSource`; validated on
    construction (sweeps, calibration of ``cameras``, image synchronisation, poses)."""

    def __init__(
        self,
        folder: str | os.PathLike,
        seq: str | None = None,
        cameras: Sequence[str] = RING_CAMERAS,
        max_sync_offset_ms: float = 50.0,
    ):
        self.folder = Path(folder)
        self.log_id = self.folder.name
        self.seq = self.log_id if seq is None else seq
        if not _SEQ_RE.match(self.seq):
            raise ValueError(f"sequence id {self.seq!r} of log {self.folder} must match [A-Za-z0-9-]+ (pass seq=)")
        if not cameras:
            raise ValueError("at least one camera is needed")
        if not self.folder.is_dir():
            raise DataFormatError(self.folder, "log folder not found")
        lidar = self.folder / "lidar"
        if not lidar.is_dir():
            raise DataFormatError(lidar, "lidar folder not found")
        self.timestamps, self._sweeps = _timestamped_files(lidar, _SWEEP_RE)
        if not self._sweeps:
            raise DataFormatError(lidar, "no sweeps (PC_<timestamp_ns>.ply)")
        self.camera_calibs = self._read_calibs(cameras)
        self.cameras = [c.model() for c in self.camera_calibs]
        self.lidar_to_reference = np.eye(4)
        self._images = [self._sync_camera(name, max_sync_offset_ms) for name in cameras]
        self.poses = self._read_poses()

    def _read_calibs(self, cameras: Sequence[str]) -> list[CameraCalib]:
        path = self.folder / CALIBRATION_FILE
        calibs = read_vehicle_calibration(path)
        for name in cameras:
            if name not in calibs:
                raise DataFormatError(path, f"no camera_data_ entry with key '{CALIB_KEY_PREFIX}{name}'")
        return [calibs[name] for name in cameras]

    def _sync_camera(self, name: str, max_offset_ms: float) -> tuple[np.ndarray, list[Path]]:
        """(image timestamps, image file nearest to each sweep) of one camera."""
        folder = self.folder / name
        if not folder.is_dir():
            raise DataFormatError(folder, "camera folder not found")
        times, files = _timestamped_files(folder, re.compile(rf"^{re.escape(name)}_(\d+)\.jpg$"))
        if not files:
            raise DataFormatError(folder, f"no images ({name}_<timestamp_ns>.jpg)")
        idx = _nearest(times, self.timestamps)
        offset_ms = np.abs(times[idx] - self.timestamps) / 1e6
        worst = int(np.argmax(offset_ms))
        if offset_ms[worst] > max_offset_ms:
            raise DataFormatError(
                folder,
                f"no image within {max_offset_ms} ms of sweep {worst} ({self._sweeps[worst].name}): the nearest, "
                f"{files[idx[worst]].name}, is {offset_ms[worst]:.3f} ms away",
            )
        return times, [files[k] for k in idx]

    def _read_poses(self) -> np.ndarray | None:
        folder = self.folder / "poses"
        if not folder.is_dir():
            return None
        poses = []
        for t in self.timestamps:
            path = folder / f"city_SE3_egovehicle_{t}.json"
            if not path.is_file():
                raise DataFormatError(path, f"pose of sweep PC_{t}.ply missing (the log has a poses/ folder)")
            poses.append(read_pose(path))
        return np.stack(poses)

    @property
    def labeled(self) -> bool:
        """Whether every sweep has a ``city_SE3_egovehicle`` pose."""
        return self.poses is not None

    def __len__(self) -> int:
        return len(self._sweeps)

    def scan_path(self, i: int) -> Path:
        return self._sweeps[i]

    def scan(self, i: int) -> np.ndarray:
        """Sweep ``i`` as float32 (N, 4), ego frame; an empty sweep is an error."""
        points = read_ply(self.scan_path(i))
        if len(points) == 0:
            raise DataFormatError(self.scan_path(i), "empty sweep (0 points)")
        return points

    def scan_bytes(self, i: int) -> bytes:
        """Sweep ``i`` as little-endian float32 (x, y, z, intensity) rows (the KITTI ``.bin`` layout)."""
        return self.scan(i).astype("<f4").tobytes()

    def _check_camera(self, camera: int) -> None:
        if not 0 <= camera < len(self.cameras):
            raise IndexError(f"log {self.log_id} has {len(self.cameras)} cameras, asked for camera {camera}")

    def image_timestamps(self, camera: int) -> np.ndarray:
        """(M,) int64 sorted timestamps [ns] of every image of camera ``camera``."""
        self._check_camera(camera)
        return self._images[camera][0]

    def image_path(self, i: int, camera: int) -> Path:
        """The image of camera ``camera`` nearest in time to sweep ``i``."""
        self._check_camera(camera)
        return self._images[camera][1][i]

    def image_file(self, i: int, camera: int) -> Path:
        return self.image_path(i, camera)

    def image(self, i: int, camera: int) -> np.ndarray:
        """That image as uint8 RGB (H, W, 3)."""
        return read_image(self.image_path(i, camera))

    def relative_poses(self, first: int, stop: int) -> np.ndarray:
        """(stop - first - 1, 4, 4) float64 ``inv(P_{t-1}) @ P_t``: maps ego points of sweep t into sweep t-1."""
        if self.poses is None:
            raise DataFormatError(self.folder / "poses", "log has no poses (unlabeled)")
        return relative_poses(self.poses[first:stop])


class ArgoverseLogWriter:
    """Write one log in the Argoverse-1 tracking layout (used by tests and the synthetic world).

    The calibration is written on construction, sweeps, poses and images as they are added.
    Either every sweep has a pose or none does (an unlabeled log has no ``poses/`` folder);
    :meth:`close` checks this."""

    def __init__(self, split_dir: str | os.PathLike, log_id: str, cameras: Sequence[CameraCalib]):
        self.folder = Path(split_dir) / log_id
        self._cameras = {c.name for c in cameras}
        (self.folder / "lidar").mkdir(parents=True, exist_ok=True)
        for name in self._cameras:
            (self.folder / name).mkdir(exist_ok=True)
        write_vehicle_calibration(self.folder / CALIBRATION_FILE, cameras)
        self._sweeps = 0
        self._poses = 0

    def add_sweep(self, timestamp_ns: int, points: np.ndarray, city_SE3_ego: np.ndarray | None) -> None:
        """Write sweep (N, 4) ego-frame points and, unless None, its (4, 4) ego -> city pose."""
        write_ply(self.folder / "lidar" / f"PC_{int(timestamp_ns)}.ply", points)
        self._sweeps += 1
        if city_SE3_ego is not None:
            (self.folder / "poses").mkdir(exist_ok=True)
            write_pose(self.folder / "poses" / f"city_SE3_egovehicle_{int(timestamp_ns)}.json", city_SE3_ego)
            self._poses += 1

    def add_image(self, camera: str, timestamp_ns: int, image: np.ndarray, quality: int = 95) -> None:
        """Write a uint8 RGB (H, W, 3) image of ``camera`` as JPEG."""
        if camera not in self._cameras:
            raise ValueError(f"camera {camera!r} is not in this log's calibration ({sorted(self._cameras)})")
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected uint8 (H, W, 3) RGB, got {image.dtype} {image.shape}")
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        (self.folder / camera / f"{camera}_{int(timestamp_ns)}.jpg").write_bytes(buf.tobytes())

    def close(self) -> None:
        """Check the log is readable: at least one sweep, and poses for all sweeps or none."""
        if self._sweeps == 0:
            raise ValueError(f"log {self.folder} has no sweeps")
        if self._poses not in (0, self._sweeps):
            raise ValueError(f"log {self.folder}: {self._poses} of {self._sweeps} sweeps have a pose (all or none)")

    def __enter__(self) -> ArgoverseLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
