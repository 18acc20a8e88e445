"""The files of an Argoverse-1 (v1.1) tracking log (:mod:`dvlo4d.data.argoverse`), read and
written: PLY sweeps, ``city_SE3_egovehicle`` pose JSON and ``vehicle_calibration_info.json``.

Conventions (argoverse-api):

* Sweep points are in the **ego-vehicle frame** (x forward, y left, z up); a PLY sweep holds x,
  y, z, intensity and laser_number.
* Poses are ``city_SE3_egovehicle`` (ego -> city): ``P @ [p_ego, 1]`` is the point in the city
  frame. Quaternions are scalar-first ``(w, x, y, z)`` (argoverse-api ``transform.quat2rotmat``).
* The calibration stores ``vehicle_SE3_camera_`` (camera -> ego); the projection uses its inverse
  ``camera_SE3_ego`` and ``K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``
  (``calibration.get_camera_intrinsic_matrix``); pixel centres are at integer ``uv``. Lens
  distortion is ignored (the writer stores zero distortion).

Every malformed file raises :class:`dvlo4d.errors.DataFormatError` naming it.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvlo4d.data.sources import CameraModel
from dvlo4d.errors import DataFormatError
from dvlo4d.geometry import matrix_to_qt, qt_to_matrix, se3_inverse

CALIB_KEY_PREFIX = "image_raw_"  # a camera's key in the calibration file: image_raw_<camera name>

# ----------------------------------------------------------------------------- PLY point clouds

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass(frozen=True)
class _PlyElement:
    name: str
    count: int
    properties: list[tuple[str, str]]  # (name, numpy type code without byte order, or "list")


def _split_header(path: Path, raw: bytes) -> tuple[list[str], int]:
    """Header lines (without ``ply``/``end_header``) and the offset of the body."""
    if not raw.startswith(b"ply"):
        raise DataFormatError(path, "not a PLY file (does not start with 'ply')")
    match = re.search(rb"^end_header[ \t]*\r?\n", raw, re.MULTILINE)
    if match is None:
        raise DataFormatError(path, "PLY header has no 'end_header' line")
    lines = raw[: match.start()].decode("ascii", errors="replace").splitlines()[1:]
    return [ln.strip() for ln in lines], match.end()


def _parse_header(path: Path, lines: list[str]) -> tuple[str | None, list[_PlyElement]]:
    """PLY byte order (None for ascii) and elements in file order."""
    byte_order: str | None = None
    fmt_seen = False
    elements: list[_PlyElement] = []
    for line in lines:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) == 3 and words[1] in _PLY_FORMATS:
            byte_order, fmt_seen = _PLY_FORMATS[words[1]], True
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in _PLY_TYPES:
            elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
        elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
            elements[-1].properties.append((words[4], "list"))
        else:
            raise DataFormatError(path, f"unsupported PLY header line {line!r}")
    if not fmt_seen:
        raise DataFormatError(path, "PLY header has no valid 'format' line")
    return byte_order, elements


def _vertex_table(path: Path, raw: bytes) -> dict[str, np.ndarray]:
    """The columns of the ``vertex`` element, by property name."""
    lines, body = _split_header(path, raw)
    byte_order, elements = _parse_header(path, lines)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise DataFormatError(path, "PLY header has no 'element vertex'")
    before, vertex = elements[: names.index("vertex")], elements[names.index("vertex")]
    for e in (*before, vertex):
        if any(t == "list" for _, t in e.properties):
            raise DataFormatError(path, f"PLY element {e.name!r} has a list property (unsupported at or before vertex)")
        if len({n for n, _ in e.properties}) != len(e.properties):
            raise DataFormatError(path, f"PLY element {e.name!r} repeats a property name")
    if byte_order is None:
        return _ascii_vertices(path, raw[body:], before, vertex)
    dtype = np.dtype([(n, byte_order + t) for n, t in vertex.properties])
    start = body + sum(e.count * np.dtype([(n, t) for n, t in e.properties]).itemsize for e in before)
    need = vertex.count * dtype.itemsize
    have = max(len(raw) - start, 0)
    if have < need:
        raise DataFormatError(
            path,
            f"truncated PLY: header promises {vertex.count} vertices x {dtype.itemsize} bytes = {need} "
            f"bytes of vertex data, the file has {have}",
        )
    table = np.frombuffer(raw, dtype=dtype, count=vertex.count, offset=start)
    return {n: table[n] for n, _ in vertex.properties}


def _ascii_vertices(path: Path, body: bytes, before: list[_PlyElement], vertex: _PlyElement) -> dict[str, np.ndarray]:
    tokens = body.split()
    skip = sum(e.count * len(e.properties) for e in before)
    width = len(vertex.properties)
    values = tokens[skip : skip + vertex.count * width]
    if len(values) < vertex.count * width:
        raise DataFormatError(
            path,
            f"truncated ASCII PLY: header promises {vertex.count} vertices x {width} values = "
            f"{vertex.count * width} values, the file has {len(values)}",
        )
    try:
        table = np.array(values, dtype=np.float64).reshape(vertex.count, width)
    except ValueError as exc:
        raise DataFormatError(path, f"ASCII PLY vertex data is not numeric ({exc})") from None
    return {n: table[:, k] for k, (n, _) in enumerate(vertex.properties)}


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """A PLY sweep as float32 (N, 4): x, y, z [m] (ego frame for Argoverse) and intensity.

    The header is parsed generically: binary (either byte order) or ASCII, any property order,
    scalar types char..double. ``x``, ``y``, ``z`` are required; ``intensity`` is taken as stored
    (not rescaled) and is 0 when absent; other properties (``laser_number``) are ignored.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataFormatError(path, f"cannot read PLY ({exc.strerror})") from None
    columns = _vertex_table(path, raw)
    missing = [k for k in ("x", "y", "z") if k not in columns]
    if missing:
        raise DataFormatError(path, f"PLY vertex has no property {', '.join(missing)} (has {', '.join(columns)})")
    n = len(columns["x"])
    intensity = columns.get("intensity", np.zeros(n))
    points = np.stack([columns["x"], columns["y"], columns["z"], intensity], axis=1).astype(np.float32)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise DataFormatError(path, f"{int(bad.sum())} point(s) with NaN or Inf, first at index {int(np.argmax(bad))}")
    return points


def write_ply(path: str | os.PathLike, points: np.ndarray, laser_number: np.ndarray | None = None) -> None:
    """Write (N, 4) points (x, y, z, intensity) as Argoverse does: binary little-endian PLY with
    float properties x, y, z, intensity, laser_number (0 when ``laser_number`` is None)."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"expected (N, 4) points, got {points.shape}")
    lasers = np.zeros(len(points), np.float32) if laser_number is None else np.asarray(laser_number, np.float32)
    if lasers.shape != (len(points),):
        raise ValueError(f"expected ({len(points)},) laser numbers, got {lasers.shape}")
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
        + "".join(f"property float {k}\n" for k in ("x", "y", "z", "intensity", "laser_number"))
        + "end_header\n"
    )
    body = np.concatenate([points, lasers[:, None]], axis=1).astype("<f4").tobytes()
    Path(path).write_bytes(header.encode("ascii") + body)


# ----------------------------------------------------------------------------- JSON: poses and calibration


def _read_json(path: Path, what: str) -> Any:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataFormatError(path, f"{what} not found") from None
    except OSError as exc:
        raise DataFormatError(path, f"cannot read {what} ({exc.strerror})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataFormatError(path, f"not valid JSON ({exc})") from None


def _field(path: Path, obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise DataFormatError(path, f"{where}: missing key {key!r}")
    return obj[key]


def _numbers(path: Path, value: Any, size: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise DataFormatError(path, f"{where}: expected {size} finite numbers, got {value!r}")
    return arr


def _rigid(path: Path, q: Any, t: Any, where: str) -> np.ndarray:
    """(4, 4) float64 from a (w, x, y, z) quaternion (normalised, as argoverse-api does) and a translation."""
    qa = _numbers(path, q, 4, f"{where} rotation")
    if np.linalg.norm(qa) < 1e-9:
        raise DataFormatError(path, f"{where} rotation: zero quaternion")
    return qt_to_matrix(qa, _numbers(path, t, 3, f"{where} translation"))


def read_pose(path: str | os.PathLike) -> np.ndarray:
    """A ``city_SE3_egovehicle_<ts>.json`` as (4, 4) float64 ego -> city."""
    path = Path(path)
    data = _read_json(path, "pose file")
    return _rigid(path, _field(path, data, "rotation", "pose"), _field(path, data, "translation", "pose"), "pose")


def write_pose(path: str | os.PathLike, city_SE3_ego: np.ndarray) -> None:
    """Write a (4, 4) ego -> city pose as Argoverse's pose JSON (canonical quaternion, w >= 0)."""
    q, t = matrix_to_qt(np.asarray(city_SE3_ego, np.float64))
    Path(path).write_text(json.dumps({"rotation": q.tolist(), "translation": t.tolist()}))


@dataclass(frozen=True)
class CameraCalib:
    """One camera: intrinsics ``K`` (3, 3) and the extrinsic ``camera_SE3_ego`` (4, 4) that maps
    ego-frame points into the camera frame (x right, y down, z forward: depth = z)."""

    name: str
    K: np.ndarray
    camera_SE3_ego: np.ndarray

    @property
    def lidar_to_image(self) -> np.ndarray:
        """(3, 4) projection ``uv ~ K @ camera_SE3_ego[:3] @ [p_ego; 1]`` (pixel centres at integer uv)."""
        return self.K @ self.camera_SE3_ego[:3]

    def model(self) -> CameraModel:
        """The camera as the shard writer sees it."""
        return CameraModel(self.name, self.lidar_to_image)


def _camera_calib(path: Path, name: str, value: Any) -> CameraCalib:
    where = f"camera {CALIB_KEY_PREFIX}{name}"
    keys = ("focal_length_x_px_", "focal_length_y_px_", "focal_center_x_px_", "focal_center_y_px_", "skew_")
    f = {k: _numbers(path, [_field(path, value, k, where)], 1, f"{where} {k}")[0] for k in keys}
    K = np.array(
        [
            [f["focal_length_x_px_"], f["skew_"], f["focal_center_x_px_"]],
            [0.0, f["focal_length_y_px_"], f["focal_center_y_px_"]],
            [0.0, 0.0, 1.0],
        ]
    )
    se3 = _field(path, value, "vehicle_SE3_camera_", where)
    rotation = _field(path, se3, "rotation", f"{where} vehicle_SE3_camera_")
    q = _field(path, rotation, "coefficients", f"{where} vehicle_SE3_camera_ rotation")
    t = _field(path, se3, "translation", f"{where} vehicle_SE3_camera_")
    vehicle_SE3_camera = _rigid(path, q, t, f"{where} vehicle_SE3_camera_")
    return CameraCalib(name, K, se3_inverse(vehicle_SE3_camera))


def read_vehicle_calibration(path: str | os.PathLike) -> dict[str, CameraCalib]:
    """Every camera of a ``vehicle_calibration_info.json``, by name (the key minus ``image_raw_``)."""
    path = Path(path)
    entries = _field(path, _read_json(path, "calibration file"), "camera_data_", "calibration")
    if not isinstance(entries, list):
        raise DataFormatError(path, "camera_data_ is not a list")
    calibs: dict[str, CameraCalib] = {}
    for k, entry in enumerate(entries):
        key = _field(path, entry, "key", f"camera_data_[{k}]")
        if isinstance(key, str) and key.startswith(CALIB_KEY_PREFIX):
            name = key[len(CALIB_KEY_PREFIX) :]
            calibs[name] = _camera_calib(path, name, _field(path, entry, "value", f"camera {key}"))
    return calibs


def write_vehicle_calibration(path: str | os.PathLike, cameras: Sequence[CameraCalib]) -> None:
    """Write cameras with Argoverse's key names (zero distortion). ``K`` must be upper triangular
    with ``K[2, 2] = 1``, the only form the file can hold."""
    entries = []
    for cam in cameras:
        K = np.asarray(cam.K, np.float64)
        if K.shape != (3, 3) or K[1, 0] or K[2, 0] or K[2, 1] or K[2, 2] != 1.0:
            raise ValueError(f"camera {cam.name}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        q, t = matrix_to_qt(se3_inverse(np.asarray(cam.camera_SE3_ego, np.float64)))
        value = {
            "focal_length_x_px_": K[0, 0],
            "focal_length_y_px_": K[1, 1],
            "focal_center_x_px_": K[0, 2],
            "focal_center_y_px_": K[1, 2],
            "skew_": K[0, 1],
            "distortion_coefficients_": [0.0, 0.0, 0.0],
            "vehicle_SE3_camera_": {"rotation": {"coefficients": q.tolist()}, "translation": t.tolist()},
        }
        entries.append({"key": CALIB_KEY_PREFIX + cam.name, "value": value})
    Path(path).write_text(json.dumps({"camera_data_": entries}, indent=1))
