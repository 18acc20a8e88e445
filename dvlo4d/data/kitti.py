"""The KITTI odometry layout: reader and a byte-compatible writer.

Layout of a KITTI odometry root (``data_odometry_velodyne``, ``_color``, ``_calib``, ``_poses``
unpacked into one folder)::

    ROOT/sequences/XX/velodyne/NNNNNN.bin   float32 (x, y, z, reflectance), LiDAR frame
    ROOT/sequences/XX/image_2/NNNNNN.png    left colour camera
    ROOT/sequences/XX/image_3/NNNNNN.png    right colour camera (optional, unused)
    ROOT/sequences/XX/calib.txt             P0..P3 (3x4), Tr (3x4 velodyne -> cam0)
    ROOT/sequences/XX/times.txt             one timestamp [s] a line
    ROOT/poses/XX.txt                       cam0 poses, 12 floats (3x4 row-major) a line

Sequences 11-21 come without ``poses/XX.txt``: they are read as *unlabeled*.

Every malformed input raises :class:`dvlo4d.errors.DataFormatError` naming the file.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from dvlo4d.errors import DataFormatError

CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")
# Sanity limits of the content checks (a flipped exponent bit gives 1e24 m or 1e180 m):
MAX_POINT_COORD_M = 1000.0  # |x|, |y|, |z| of a LiDAR point (HDL-64E: 120 m range; VLP-32C: 200 m)
MAX_POSE_TRANSLATION_M = 1.0e7  # |t| of an absolute pose (a planet-sized bound)
RIGID_TOL = 1e-2  # max |R^T R - I| and |det R - 1| (text poses of 7 digits are ~1e-6 off)
_FRAME_RE = re.compile(r"^(\d{6})\.(bin|png)$")


# ----------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class KittiCalib:
    """Calibration of one sequence. ``P*`` are (3, 4) projections of rectified cam0 coordinates;
    ``Tr`` is the (4, 4) velodyne -> cam0 transform."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    Tr: np.ndarray

    @property
    def lidar_to_image2(self) -> np.ndarray:
        """(3, 4) projection of LiDAR points into image_2: ``P2 @ Tr`` (docs/ARCHITECTURE.md, "Frames and conventions")."""
        return self.P2 @ self.Tr

    def as_dict(self) -> dict[str, list[float]]:
        """Plain floats (3x4 for P*, 4x4 for Tr) for JSON manifests and checkpoints."""
        return {k: getattr(self, k).tolist() for k in CALIB_KEYS}


def _parse_floats(path: Path, text: str, where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError as exc:
        raise DataFormatError(path, f"{where}: not a list of numbers ({exc})") from None
    if not np.all(np.isfinite(values)):
        raise DataFormatError(path, f"{where}: contains NaN or Inf")
    return values


def read_calib(path: str | os.PathLike) -> KittiCalib:
    """Parse a KITTI odometry ``calib.txt`` (keys P0, P1, P2, P3, Tr; 12 values each)."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "calib.txt not found")
    entries: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataFormatError(path, f"line {lineno}: expected 'KEY: v1 ... v12', got {line!r}")
        values = _parse_floats(path, rest, f"line {lineno} ({key.strip()})")
        if values.size != 12:
            raise DataFormatError(path, f"line {lineno} ({key.strip()}): expected 12 values, got {values.size}")
        entries[key.strip()] = values.reshape(3, 4)
    missing = [k for k in CALIB_KEYS if k not in entries]
    if missing == ["Tr"]:
        raise DataFormatError(
            path,
            "missing calib key 'Tr' (the velodyne->cam0 transform). This is the calib.txt of the "
            "colour/grey image zip; use the one from data_odometry_calib.zip, which has Tr.",
        )
    if missing:
        raise DataFormatError(path, f"missing calib key(s) {', '.join(missing)}")
    Tr = np.eye(4)
    Tr[:3] = entries["Tr"]
    return KittiCalib(entries["P0"], entries["P1"], entries["P2"], entries["P3"], Tr)


def _fmt(values: np.ndarray) -> str:
    """Scientific notation with the shortest digits that read back to the same float64."""
    return " ".join(np.format_float_scientific(v, unique=True, trim="0", exp_digits=2) for v in values)


def write_calib(path: str | os.PathLike, calib: KittiCalib) -> None:
    """Write ``calib.txt`` as KITTI does (``KEY: 12 values`` a line, Tr as its top 3x4)."""
    lines = [f"{k}: {_fmt(np.asarray(getattr(calib, k))[:3].reshape(-1))}" for k in CALIB_KEYS]
    Path(path).write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- scans and images


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """A velodyne scan as float32 (N, 4): x, y, z [m] in the LiDAR frame and reflectance."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataFormatError(path, f"cannot read scan ({exc.strerror})") from None
    return decode_velodyne(raw, path)


def decode_velodyne(raw: bytes, path: str | os.PathLike = "<bytes>") -> np.ndarray:
    """Decode KITTI velodyne bytes; ``path`` only names the source in errors."""
    if len(raw) == 0:
        raise DataFormatError(path, "empty scan (0 bytes)")
    if len(raw) % 16:
        raise DataFormatError(path, f"truncated scan: {len(raw)} bytes is not a multiple of 16 (float32 x, y, z, r)")
    points = np.frombuffer(raw, dtype=np.float32).reshape(-1, 4)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise DataFormatError(path, f"{int(bad.sum())} point(s) with NaN or Inf, first at index {int(np.argmax(bad))}")
    far = (np.abs(points[:, :3]) > MAX_POINT_COORD_M).any(axis=1)
    if far.any():
        raise DataFormatError(
            path,
            f"{int(far.sum())} point(s) farther than {MAX_POINT_COORD_M:g} m, first at index "
            f"{int(np.argmax(far))} ({np.abs(points[far][0, :3]).max():.3g} m): corrupt scan",
        )
    return points


def write_velodyne(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write (N, 4) points as KITTI's raw little-endian float32."""
    points = np.asarray(points, dtype="<f4")
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"expected (N, 4) points, got {points.shape}")
    Path(path).write_bytes(points.tobytes())


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An image as uint8 RGB (H, W, 3)."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "image not found")
    return decode_image(path.read_bytes(), path)


def decode_image(raw: bytes, path: str | os.PathLike = "<bytes>") -> np.ndarray:
    """Decode PNG/JPEG bytes to uint8 RGB (H, W, 3); ``path`` only names the source in errors."""
    img = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_COLOR) if raw else None
    if img is None:
        raise DataFormatError(path, f"unreadable image ({len(raw)} bytes; not a valid PNG/JPEG)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG bytes of a uint8 RGB (H, W, 3) image."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected uint8 (H, W, 3) RGB, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a uint8 RGB image as PNG."""
    Path(path).write_bytes(encode_png(image))


# ----------------------------------------------------------------------------- poses and times


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """KITTI poses file (12 floats a line, 3x4 row-major) as float64 (N, 4, 4)."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "poses file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        values = _parse_floats(path, line, f"line {lineno}")
        if values.size != 12:
            raise DataFormatError(path, f"line {lineno}: expected 12 values, got {values.size}")
        rows.append(values)
    if not rows:
        raise DataFormatError(path, "no poses")
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = np.stack(rows).reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    problem = rigid_problem(poses, MAX_POSE_TRANSLATION_M)
    if problem:
        index, what = problem
        raise DataFormatError(path, f"line {index + 1}: {what}")
    return poses


def rigid_problem(poses: np.ndarray, max_translation: float, tol: float = RIGID_TOL) -> tuple[int, str] | None:
    """(index, what) of the first pose of (N, 4, 4) ``poses`` that is not a rigid transform
    (rotation block orthonormal with det +1 within ``tol``, bottom row 0 0 0 1, ``|t| <=
    max_translation``); None if all are."""
    R, t = poses[:, :3, :3], poses[:, :3, 3]  # (N, 3, 3), (N, 3)
    with np.errstate(over="ignore", invalid="ignore"):  # garbage may overflow: it fails the checks
        ortho = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))  # (N,)
        det = np.linalg.det(R)
    bottom = np.abs(poses[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    reach = np.abs(t).max(axis=1)  # largest translation component (a norm could overflow)
    checks = (
        (~(ortho <= tol), lambda i: f"rotation is not orthonormal (max |R^T R - I| = {ortho[i]:.3g})"),
        (~(np.abs(det - 1) <= tol), lambda i: f"rotation has determinant {det[i]:.3g}, not +1"),
        (bottom > 0, lambda i: f"bottom row {poses[i, 3].tolist()} is not 0 0 0 1"),
        (reach > max_translation, lambda i: f"translation of {reach[i]:.3g} m exceeds {max_translation:g} m"),
    )
    for bad, message in checks:
        if bad.any():
            i = int(np.argmax(bad))
            return i, f"not a rigid pose: {message(i)}"
    return None


def write_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write (N, 4, 4) (or (N, 3, 4)) poses as a KITTI poses file."""
    poses = np.asarray(poses, dtype=np.float64)
    Path(path).write_text("".join(_fmt(p[:3].reshape(-1)) + "\n" for p in poses))


def read_times(path: str | os.PathLike) -> np.ndarray:
    """``times.txt`` as float64 (N,) seconds."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "times.txt not found")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    values = [_parse_floats(path, ln, f"line {i}") for i, ln in enumerate(lines, 1)]
    for i, v in enumerate(values, 1):
        if v.size != 1:
            raise DataFormatError(path, f"line {i}: expected one timestamp, got {v.size} values")
    return np.array([v[0] for v in values], dtype=np.float64)


def write_times(path: str | os.PathLike, times: np.ndarray) -> None:
    """Write timestamps one a line, in KITTI's scientific notation."""
    Path(path).write_text("".join(_fmt(np.array([t])) + "\n" for t in np.asarray(times, np.float64)))


# ----------------------------------------------------------------------------- sequences


def _frame_files(folder: Path, ext: str) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if _FRAME_RE.match(p.name) and p.suffix == ext)
    for i, p in enumerate(files):
        if int(p.stem) != i:
            raise DataFormatError(folder, f"frame files are not numbered 0..N-1: expected {i:06d}{ext}, found {p.name}")
    return files


@dataclass
class KittiSequence:
    """One sequence of a KITTI odometry root; validated on construction."""

    root: Path
    seq: str
    calib: KittiCalib = field(init=False)
    times: np.ndarray = field(init=False)
    poses: np.ndarray | None = field(init=False)  # (N, 4, 4) cam0 poses, None when unlabeled
    num_frames: int = field(init=False)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        folder = self.folder
        if not folder.is_dir():
            here = (
                sorted(p.name for p in (self.root / "sequences").iterdir())
                if (self.root / "sequences").is_dir()
                else []
            )
            found = (
                f"{self.root / 'sequences'} holds {', '.join(here[:12]) or 'nothing'}"
                if (self.root / "sequences").is_dir()
                else f"{self.root} has no sequences/ folder"
            )
            raise DataFormatError(
                folder,
                f"sequence folder not found ({found}). A KITTI odometry root looks like ROOT/sequences/00/"
                f"{{velodyne/000000.bin, image_2/000000.png, calib.txt, times.txt}} and ROOT/poses/00.txt "
                f"(the four zips of the odometry benchmark unpacked into one folder); --kitti-root is ROOT",
            )
        velo = folder / "velodyne"
        if not velo.is_dir():
            raise DataFormatError(velo, "velodyne folder not found (unpack data_odometry_velodyne.zip here)")
        self.calib = read_calib(folder / "calib.txt")
        self.times = read_times(folder / "times.txt")
        self._scans = _frame_files(velo, ".bin")
        img = folder / "image_2"
        self._images = _frame_files(img, ".png") if img.is_dir() else None
        pose_file = self.root / "poses" / f"{self.seq}.txt"
        self.poses = read_poses(pose_file) if pose_file.is_file() else None
        self.num_frames = len(self._scans)
        counts = {"velodyne/": len(self._scans), "times.txt": len(self.times)}
        if self._images is not None:
            counts["image_2/"] = len(self._images)
        if self.poses is not None:
            counts[f"poses/{self.seq}.txt"] = len(self.poses)
        if len(set(counts.values())) > 1:
            detail = ", ".join(f"{k} has {v}" for k, v in counts.items())
            raise DataFormatError(folder, f"frame counts disagree: {detail}")
        if self.num_frames == 0:
            raise DataFormatError(velo, "no scans")

    @property
    def folder(self) -> Path:
        return self.root / "sequences" / self.seq

    @property
    def labeled(self) -> bool:
        """Whether ground-truth poses exist (sequences 00-10 of KITTI)."""
        return self.poses is not None

    @property
    def has_images(self) -> bool:
        return self._images is not None

    def scan_path(self, i: int) -> Path:
        return self._scans[i]

    def image_path(self, i: int) -> Path:
        if self._images is None:
            raise DataFormatError(
                self.folder / "image_2", "image_2 folder not found (unpack data_odometry_color.zip here)"
            )
        return self._images[i]

    def scan(self, i: int) -> np.ndarray:
        """Scan ``i`` as float32 (N, 4)."""
        return read_velodyne(self.scan_path(i))

    def image(self, i: int) -> np.ndarray:
        """image_2 of frame ``i`` as uint8 RGB (H, W, 3)."""
        return read_image(self.image_path(i))

    def __len__(self) -> int:
        return self.num_frames


def list_sequences(root: str | os.PathLike) -> list[str]:
    """Sequence ids (sorted) under ``ROOT/sequences``."""
    seq_root = Path(root) / "sequences"
    if not seq_root.is_dir():
        raise DataFormatError(seq_root, "not a KITTI odometry root (no sequences/ folder)")
    return sorted(p.name for p in seq_root.iterdir() if p.is_dir())


def open_sequence(root: str | os.PathLike, seq: str) -> KittiSequence:
    """Open and validate one sequence."""
    return KittiSequence(Path(root), seq)


def parse_sequence_list(spec: str) -> list[str]:
    """``"00-06"``, ``"07,09"`` or ``"00-02,05"`` to two-digit ids; a part that is not a number
    range (an Argoverse log id such as ``c6911883-1843-3727-8eaa-41dc8cda8993``) is kept as is."""
    out: list[str] = []
    for part in filter(None, (p.strip() for p in spec.split(","))):
        lo, dash, hi = part.partition("-")
        if dash and lo.isdigit() and hi.isdigit():
            if int(lo) > int(hi):
                raise ValueError(f"bad sequence range {part!r}")
            out.extend(f"{i:02d}" for i in range(int(lo), int(hi) + 1))
        else:
            out.append(f"{int(part):02d}" if part.isdigit() else part)
    return out


class KittiSequenceWriter:
    """Write one sequence frame by frame in the KITTI layout (used by the synthetic world).

    ``poses`` and ``times`` are written on :meth:`close`; pass ``labeled=False`` to write a
    sequence without ground truth (like KITTI 11-21)."""

    def __init__(self, root: str | os.PathLike, seq: str, calib: KittiCalib, labeled: bool = True):
        self.root, self.seq, self.labeled = Path(root), seq, labeled
        self.folder = self.root / "sequences" / seq
        (self.folder / "velodyne").mkdir(parents=True, exist_ok=True)
        (self.folder / "image_2").mkdir(parents=True, exist_ok=True)
        write_calib(self.folder / "calib.txt", calib)
        self._poses: list[np.ndarray] = []
        self._times: list[float] = []

    def add_frame(self, scan: np.ndarray, image: np.ndarray, pose: np.ndarray | None, time: float) -> None:
        """Append a frame: scan (N, 4), image uint8 RGB, cam0 pose (4, 4), timestamp [s]."""
        i = len(self._times)
        write_velodyne(self.folder / "velodyne" / f"{i:06d}.bin", scan)
        write_image(self.folder / "image_2" / f"{i:06d}.png", image)
        if self.labeled:
            if pose is None:
                raise ValueError("a labeled sequence needs a pose per frame")
            self._poses.append(np.asarray(pose, np.float64))
        self._times.append(float(time))

    def close(self) -> None:
        write_times(self.folder / "times.txt", np.array(self._times))
        if self.labeled:
            (self.root / "poses").mkdir(parents=True, exist_ok=True)
            write_poses(self.root / "poses" / f"{self.seq}.txt", np.stack(self._poses))

    def __enter__(self) -> KittiSequenceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
