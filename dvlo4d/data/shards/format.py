"""The clip shard format: webdataset tar files of clips (KITTI, Argoverse, synthetic) and their
manifest.

A *clip* is ``clip_len + 1`` consecutive frames of one sequence (``clip_len`` frame pairs). Each
clip is ONE webdataset sample (key ``<seq>_<first frame:06d>``, no dots) whose members sit next
to each other in the tar, in this order::

    <key>.meta.json       sequence, first frame, frame indices, labeled, cameras, Tr (4x4)
    <key>.000.bin         frame 0: float32 (x, y, z, r) rows in the LiDAR frame: the KITTI
                          velodyne bytes unchanged (Argoverse: the PLY sweep's x, y, z, intensity)
    <key>.000.png         frame 0, camera 0: the image file's bytes, unchanged (PNG or .jpg)
    <key>.000.cam1.jpg    frame 0, camera 1 (multi-camera sets only; then cam2, ...)
    <key>.000.pose.npy    frame 0: float64 (4, 4) T_rel of the pair (frame-1 -> frame), LiDAR
    ...                   frame; the identity for the clip's frame 0 (no incoming pair). Absent
                          for unlabeled sequences.

Per sequence the manifest holds the cameras (name, the (3, 4) LiDAR -> image projection, the
image file type, the image size) and ``Tr``, the LiDAR -> pose-file frame (KITTI: velodyne ->
cam0; Argoverse: the identity, poses are ego-frame). Format version 1 (single camera, ``P2`` and
``Tr``) and 2 (no checksums) are still read.

Integrity (format version 3): the manifest records every shard's size and every member's CRC-32.
Opening a set (:mod:`.reader`) compares each tar's size with the manifest (a rewritten,
truncated or empty tar is refused at set-up, by file name); every read verifies the members'
CRC-32s and then their content (finite scans within ``kitti.MAX_POINT_COORD_M``, rigid poses,
images of the sequence's size), so a damaged member is a :class:`DataFormatError` naming the
shard and member, which training skips and counts.

Untrusted manifests (:mod:`.manifest`): every field must have its JSON type, shard names must be
plain file names and sequence ids plain ids (:func:`shard_name_problem`), or the set is refused
naming the manifest and the entry, so that no name reads outside the set's folder, writes
outside an output folder (evaluation names its files after the sequences) or adds syntax to a
``pipe:`` command.

Shards are plain USTAR tar files (one 512-byte header per member), so ``wds.WebDataset`` reads
them as they are. Beside them, ``manifest.json`` holds the format version, the creation config,
every sequence with its frame count, every shard with its size, and every clip with its shard,
byte range and member offsets. The reader uses the offsets to read a clip with one seek and one
contiguous read, which makes a per-clip shuffle across all shards as cheap as streaming a shard
(a full-size clip is ~150 MB, so one seek per clip is negligible).

Two kinds of shard sets:

* ``clips`` (training): clips start every ``stride`` frames (default ``clip_len``: consecutive
  clips share their boundary frame); frames after the last whole clip are reported, a sequence
  shorter than one clip is reported and contributes no clip.
* ``sequences`` (validation/test): every sequence is cut into chunks of ``clip_len`` pairs that
  share their boundary frame, the last one shorter, so the chunks read back in order give the
  whole sequence.

Writing is atomic and resumable (:mod:`.writer`): a shard is written to a temporary file beside
it and renamed when complete (:func:`dvlo4d.runtime.files.atomic_write`); after every shard
``manifest.partial.json`` records what is done, and ``manifest.json`` appears only at the very
end. Re-running the same command continues after the last complete shard.

This module holds the format itself: its names and constants, the member names of a clip, the
manifest's clip record (:class:`ClipEntry`), the decoded clip (:class:`RawClip`) and the checks
and codecs of single members that the writer and the reader share.
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.errors import DataFormatError

FORMAT = "dvlo4d-clip-shards"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
MANIFEST = "manifest.json"
PARTIAL_MANIFEST = "manifest.partial.json"
KINDS = ("clips", "sequences")
BLOCK = 512  # bytes of a tar header; member data is padded to a multiple of it
MAX_PAIR_TRANSLATION_M = 100.0  # |t| of one frame pair's relative pose (1000 km/h at 10 Hz is 28 m)
_SEQ_RE = re.compile(r"^[A-Za-z0-9-]+$")
# a shard file name: no path separator, no shell metacharacter, not starting with '.' or '-'
_SHARD_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._-]*$")
_SIZE_RE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][0-9]+)?)\s*([KMGT]?i?B?)?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "B": 1, "K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}


def parse_size(text: str) -> int:
    """``"1GB"``, ``"500MB"``, ``"2e9"``, ``"64KiB"`` to bytes (decimal units; ``i`` = binary)."""
    match = _SIZE_RE.match(str(text))
    if not match:
        raise ValueError(f"bad size {text!r}; expected e.g. 1GB, 500MB, 2e9")
    unit = (match.group(2) or "").upper()
    scale = _UNITS[unit[:1]] if unit[:1] in _UNITS else 1
    if "I" in unit:
        scale = 1024 ** ("KMGT".index(unit[0]) + 1)
    return int(float(match.group(1)) * scale)


# ----------------------------------------------------------------------------- names


def is_sequence_id(seq: str) -> bool:
    """Whether ``seq`` is a plain sequence id (letters, digits, '-'): it becomes a tar key and
    names output files."""
    return bool(_SEQ_RE.match(seq))


def clip_key(seq: str, first_frame: int) -> str:
    """Clip key ``<seq>_<first frame, 6 digits>``; never contains a dot."""
    if not is_sequence_id(seq):
        raise ValueError(f"sequence id {seq!r} must be letters, digits or '-' (it becomes a tar key)")
    return f"{seq}_{first_frame:06d}"


def shard_name_problem(name: str) -> str | None:
    """None for a plain shard file name, else why it is not one: the name is joined to the set's
    folder (or URL, or ``pipe:`` command), so it must not leave it or carry shell syntax."""
    if not _SHARD_NAME_RE.match(name) or ".." in name:
        return (
            f"{name!r} is not a plain file name (letters, digits, '.', '_', '-'; not starting with '.' or '-'; "
            f"no '/', no '..', no spaces or shell characters)"
        )
    return None


def image_suffix(position: int, camera: int, ext: str) -> str:
    """Member suffix of camera ``camera``'s image (``ext`` "png"/"jpg"): camera 0 keeps the
    single-camera name ``000.png``, the others are ``000.cam1.jpg``, ..."""
    return f"{position:03d}.{ext}" if camera == 0 else f"{position:03d}.cam{camera}.{ext}"


def frame_suffixes(position: int, labeled: bool, image_exts: tuple[str, ...] = ("png",)) -> tuple[str, ...]:
    """Member suffixes of the frame at ``position`` of a clip, in tar order (one image per camera)."""
    names = (f"{position:03d}.bin", *(image_suffix(position, k, e) for k, e in enumerate(image_exts)))
    return names + ((f"{position:03d}.pose.npy",) if labeled else ())


def image_ext(path: Path) -> str:
    """The member file type of an image file: ``png`` or ``jpg`` (``.jpeg`` is ``jpg``)."""
    ext = path.suffix.lower().lstrip(".")
    if ext not in ("png", "jpg", "jpeg"):
        raise DataFormatError(path, "images must be .png or .jpg files")
    return "jpg" if ext == "jpeg" else ext


def member_bytes(size: int) -> int:
    """Bytes a member of ``size`` data bytes takes in a tar: its header and its padded data."""
    return BLOCK + -(-size // BLOCK) * BLOCK


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class ClipEntry:
    """One clip of a manifest: where it is and what it holds.

    ``members`` is ``((suffix, data_offset, size), ...)`` with offsets in bytes from the start of
    the shard; ``offset``/``nbytes`` span the clip's members (headers included); ``crc32`` the
    members' CRC-32s in the same order (None in manifests before format version 3)."""

    key: str
    shard: str
    sequence: str
    first_frame: int
    num_frames: int
    offset: int
    nbytes: int
    members: tuple[tuple[str, int, int], ...]
    crc32: tuple[int, ...] | None = None

    @property
    def num_pairs(self) -> int:
        return self.num_frames - 1

    def as_dict(self) -> dict:
        return {
            "key": self.key,
            "shard": self.shard,
            "sequence": self.sequence,
            "first_frame": self.first_frame,
            "num_frames": self.num_frames,
            "offset": self.offset,
            "bytes": self.nbytes,
            "members": [list(m) for m in self.members],
            **({"crc32": list(self.crc32)} if self.crc32 is not None else {}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> ClipEntry:
        members = tuple((str(s), int(o), int(n)) for s, o, n in d["members"])
        crc = tuple(int(c) for c in d["crc32"]) if "crc32" in d else None
        return cls(
            d["key"],
            d["shard"],
            d["sequence"],
            int(d["first_frame"]),
            int(d["num_frames"]),
            int(d["offset"]),
            int(d["bytes"]),
            members,
            crc,
        )


@dataclass
class RawClip:
    """Decoded frames of one clip (or a stretch of one sequence), before any transform.

    ``rel_poses[i]`` (float64 (F-1, 4, 4)) maps points of frame i+1 into frame i (LiDAR frame);
    None for unlabeled sequences. ``frame_index`` (F,) are the source frame numbers.
    ``images[t][k]`` is camera k's image of frame t; ``lidar_to_image[k]`` its projection."""

    key: str
    sequence: str
    frame_index: np.ndarray  # (F,) int64
    scans: list[np.ndarray]  # F x float32 (N_i, 4)
    images: list[list[np.ndarray]]  # F x N_c x uint8 (h, w, 3) RGB
    rel_poses: np.ndarray | None  # (F-1, 4, 4) float64
    lidar_to_image: np.ndarray  # (N_c, 3, 4) float64, KITTI: P2 @ Tr
    Tr: np.ndarray  # (4, 4) LiDAR -> frame of the pose files (KITTI velodyne -> cam0)

    def __len__(self) -> int:
        return len(self.scans)

    @property
    def num_cameras(self) -> int:
        return len(self.lidar_to_image)


# ----------------------------------------------------------------------------- members


def check_image_size(image: np.ndarray, camera: dict, where: str | os.PathLike) -> None:
    """A camera's images all have the size of its first (manifest ``image_size``, if recorded)."""
    want = camera.get("image_size")
    if want is not None and list(image.shape[:2]) != list(want):
        raise DataFormatError(
            where,
            f"image of {image.shape[1]} x {image.shape[0]} px, but camera {camera['name']}'s "
            f"images are {want[1]} x {want[0]} px",
        )


def encode_pose(pose: np.ndarray) -> bytes:
    """A ``<pos>.pose.npy`` member: the (4, 4) pose as a float64 ``.npy`` file."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(pose, np.float64), allow_pickle=False)
    return buf.getvalue()


def decode_pose(raw: bytes, where: str) -> np.ndarray:
    """A ``<pos>.pose.npy`` member, checked: a finite rigid (4, 4) transform whose translation is
    at most :data:`MAX_PAIR_TRANSLATION_M`."""
    try:
        pose = np.load(io.BytesIO(raw), allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        raise DataFormatError(where, f"unreadable pose ({exc})") from None
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise DataFormatError(where, f"pose must be a finite (4, 4) array, got {pose.shape}")
    problem = kitti.rigid_problem(pose[None].astype(np.float64), MAX_PAIR_TRANSLATION_M)
    if problem:
        raise DataFormatError(where, problem[1])
    return pose.astype(np.float64)
