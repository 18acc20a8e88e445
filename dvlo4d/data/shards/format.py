"""Clip shards: webdataset tar files of clips (KITTI, Argoverse, synthetic), their manifest, a
writer and a reader.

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
Opening a set compares each tar's size with the manifest (a rewritten, truncated or empty tar is
refused at set-up, by file name); every read verifies the members' CRC-32s and then their content
(finite scans within ``kitti.MAX_POINT_COORD_M``, rigid poses, images of the sequence's size), so
a damaged member is a :class:`DataFormatError` naming the shard and member, which training skips
and counts.

Untrusted manifests: every field must have its JSON type, shard names must be plain file names
and sequence ids plain ids (:func:`shard_name_problem`), or the set is refused naming the manifest
and the entry, so that no name reads outside the set's folder, writes outside an output folder
(evaluation names its files after the sequences) or adds syntax to a ``pipe:`` command.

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

Writing is atomic and resumable: a shard is written to ``*.tar.tmp`` and renamed when complete;
after every shard ``manifest.partial.json`` records what is done, and ``manifest.json`` appears
only at the very end. Re-running the same command continues after the last complete shard.
"""
from __future__ import annotations

import io
import json
import os
import re
import sys
import tarfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NoReturn

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.data.sources import CameraModel, FrameSource, KittiSource
from dvlo4d.errors import ConfigError, DataFormatError

FORMAT = "dvlo4d-clip-shards"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
DATASETS = ("kitti", "argoverse")
MANIFEST = "manifest.json"
PARTIAL_MANIFEST = "manifest.partial.json"
KINDS = ("clips", "sequences")
_BLOCK = 512
_SEQ_RE = re.compile(r"^[A-Za-z0-9-]+$")
# a shard file name: no path separator, no shell metacharacter, not starting with '.' or '-'
_SHARD_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._-]*$")
_SIZE_RE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][0-9]+)?)\s*([KMGT]?i?B?)?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "B": 1, "K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}
MAX_PAIR_TRANSLATION_M = 100.0  # |t| of one frame pair's relative pose (1000 km/h at 10 Hz is 28 m)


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


def clip_key(seq: str, first_frame: int) -> str:
    """Clip key ``<seq>_<first frame, 6 digits>``; never contains a dot."""
    if not _SEQ_RE.match(seq):
        raise ValueError(f"sequence id {seq!r} must be letters, digits or '-' (it becomes a tar key)")
    return f"{seq}_{first_frame:06d}"


def image_suffix(position: int, camera: int, ext: str) -> str:
    """Member suffix of camera ``camera``'s image (``ext`` "png"/"jpg"): camera 0 keeps the
    single-camera name ``000.png``, the others are ``000.cam1.jpg``, ..."""
    return f"{position:03d}.{ext}" if camera == 0 else f"{position:03d}.cam{camera}.{ext}"


def frame_suffixes(position: int, labeled: bool, image_exts: tuple[str, ...] = ("png",)) -> tuple[str, ...]:
    """Member suffixes of the frame at ``position`` of a clip, in tar order (one image per camera)."""
    names = (f"{position:03d}.bin", *(image_suffix(position, k, e) for k, e in enumerate(image_exts)))
    return names + ((f"{position:03d}.pose.npy",) if labeled else ())


def _image_ext(path: Path) -> str:
    ext = path.suffix.lower().lstrip(".")
    if ext not in ("png", "jpg", "jpeg"):
        raise DataFormatError(path, "images must be .png or .jpg files")
    return "jpg" if ext == "jpeg" else ext


def _padded(n: int) -> int:
    return -(-n // _BLOCK) * _BLOCK


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


# ----------------------------------------------------------------------------- manifest records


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
            "key": self.key, "shard": self.shard, "sequence": self.sequence,
            "first_frame": self.first_frame, "num_frames": self.num_frames,
            "offset": self.offset, "bytes": self.nbytes, "members": [list(m) for m in self.members],
            **({"crc32": list(self.crc32)} if self.crc32 is not None else {}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "ClipEntry":
        members = tuple((str(s), int(o), int(n)) for s, o, n in d["members"])
        crc = tuple(int(c) for c in d["crc32"]) if "crc32" in d else None
        return cls(d["key"], d["shard"], d["sequence"], int(d["first_frame"]), int(d["num_frames"]),
                   int(d["offset"]), int(d["bytes"]), members, crc)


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


def read_source_clip(source: FrameSource, first: int, num_frames: int, key: str | None = None) -> RawClip:
    """Frames ``first .. first + num_frames - 1`` of a sequence, read from its dataset folder."""
    idx = np.arange(first, first + num_frames, dtype=np.int64)
    rel = source.relative_poses(first, first + num_frames) if source.labeled else None
    # scan_bytes is validated by the source (FrameSource): parse without checking twice
    scans = [np.frombuffer(source.scan_bytes(int(i)), dtype="<f4").reshape(-1, 4) for i in idx]
    images = [[kitti.read_image(source.image_file(int(i), k)) for k in range(len(source.cameras))] for i in idx]
    return RawClip(key or clip_key(source.seq, first), source.seq, idx, scans, images, rel,
                   np.stack([c.lidar_to_image for c in source.cameras]), np.array(source.lidar_to_reference))


def read_kitti_clip(seq: kitti.KittiSequence, first: int, num_frames: int, key: str | None = None) -> RawClip:
    """Frames ``first .. first + num_frames - 1`` of a KITTI sequence as a :class:`RawClip`."""
    return read_source_clip(KittiSource(seq), first, num_frames, key)


# ----------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class ClipPlan:
    """A clip to write: sequence, first frame, number of frames."""

    sequence: str
    first_frame: int
    num_frames: int

    @property
    def key(self) -> str:
        return clip_key(self.sequence, self.first_frame)


def plan_clips(num_frames: int, seq: str, clip_len: int, stride: int, kind: str) -> tuple[list[ClipPlan], str | None]:
    """The clips of one sequence and a note when frames stay uncovered (None if all covered)."""
    if kind == "sequences":
        starts = range(0, max(num_frames - 1, 0), clip_len)
        plans = [ClipPlan(seq, s, min(clip_len, num_frames - 1 - s) + 1) for s in starts]
        note = None if plans else f"sequence {seq}: {num_frames} frame(s), no frame pair: not written"
        return plans, note
    plans = [ClipPlan(seq, s, clip_len + 1) for s in range(0, num_frames - clip_len, stride)]
    if not plans:
        return [], (f"sequence {seq}: {num_frames} frames is shorter than one clip of {clip_len + 1} "
                    f"frames: no clip written")
    covered = plans[-1].first_frame + clip_len + 1
    note = None
    if covered < num_frames:
        note = f"sequence {seq}: the last {num_frames - covered} of {num_frames} frames are in no clip"
    return plans, note


# ----------------------------------------------------------------------------- writer


class _ShardFile:
    """One tar being written to ``<final>.tmp``; ``close()`` renames it into place."""

    def __init__(self, path: Path):
        self.path = path
        self.tmp = path.with_name(path.name + ".tmp")
        self._tar = tarfile.open(self.tmp, "w", format=tarfile.USTAR_FORMAT)
        self.clips: list[ClipEntry] = []

    @property
    def nbytes(self) -> int:
        return self._tar.offset

    def add_clip(self, key: str, plan: ClipPlan, members: list[tuple[str, bytes]]) -> ClipEntry:
        start = self._tar.offset
        records, crcs = [], []
        for suffix, data in members:
            info = tarfile.TarInfo(f"{key}.{suffix}")
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            header = self._tar.offset
            self._tar.addfile(info, io.BytesIO(data))
            records.append((suffix, header + _BLOCK, len(data)))
            crcs.append(zlib.crc32(data))
        entry = ClipEntry(key, self.path.name, plan.sequence, plan.first_frame, plan.num_frames,
                          start, self._tar.offset - start, tuple(records), tuple(crcs))
        self.clips.append(entry)
        return entry

    def close(self) -> dict:
        self._tar.close()
        os.replace(self.tmp, self.path)
        return {"name": self.path.name, "bytes": self.path.stat().st_size, "num_clips": len(self.clips)}


def camera_records(source: FrameSource) -> list[dict]:
    """The manifest's description of a sequence's cameras (name, projection, image file type)."""
    if not source.cameras:
        raise DataFormatError(source.folder, "no camera")
    return [{"name": c.name, "lidar_to_image": np.asarray(c.lidar_to_image, np.float64).tolist(),
             "image_ext": _image_ext(source.image_file(0, k)),
             "image_size": list(kitti.read_image(source.image_file(0, k)).shape[:2])}  # (h, w) of frame 0
            for k, c in enumerate(source.cameras)]


def clip_members(source: FrameSource, plan: ClipPlan, cameras: list[dict]) -> list[tuple[str, bytes]]:
    """The tar members (suffix, bytes) of one clip, read from the dataset folder and validated."""
    frames = range(plan.first_frame, plan.first_frame + plan.num_frames)
    labeled = source.labeled
    meta = {
        "sequence": plan.sequence, "first_frame": plan.first_frame, "num_frames": plan.num_frames,
        "frame_index": list(frames), "labeled": labeled, "cameras": cameras,
        "Tr": np.asarray(source.lidar_to_reference).tolist(),
    }
    members: list[tuple[str, bytes]] = [("meta.json", json.dumps(meta).encode())]
    rel = source.relative_poses(frames.start, frames.stop) if labeled else None
    for pos, frame in enumerate(frames):
        members.append((f"{pos:03d}.bin", source.scan_bytes(frame)))
        for k, cam in enumerate(cameras):
            path = source.image_file(frame, k)
            if _image_ext(path) != cam["image_ext"]:
                raise DataFormatError(path, f"camera {cam['name']}: a .{_image_ext(path)} among .{cam['image_ext']} images")
            image = path.read_bytes()
            _check_image_size(kitti.decode_image(image, path), cam, path)
            members.append((image_suffix(pos, k, cam["image_ext"]), image))
        if labeled:
            pose = np.eye(4) if pos == 0 else rel[pos - 1]
            members.append((f"{pos:03d}.pose.npy", _npy_bytes(np.ascontiguousarray(pose, np.float64))))
    return members


def _check_image_size(image: np.ndarray, camera: dict, where: str | os.PathLike) -> None:
    """A camera's images all have the size of its first (manifest ``image_size``, if recorded)."""
    want = camera.get("image_size")
    if want is not None and list(image.shape[:2]) != list(want):
        raise DataFormatError(where, f"image of {image.shape[1]} x {image.shape[0]} px, but camera {camera['name']}'s "
                                     f"images are {want[1]} x {want[0]} px")


def _atomic_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


@dataclass
class WriteConfig:
    """What ``dvlo4d shards`` was asked to do (stored in the manifest as ``created``).

    ``root`` is a KITTI odometry root (``dataset="kitti"``, ``sequences`` are its ids) or an
    Argoverse-1 tracking root (``dataset="argoverse"``, ``split`` train/val/test; ``sequences``
    are indices "00".. into the split's logs sorted by log id, or log ids; empty = all logs;
    ``cameras`` the Argoverse cameras to keep, in order; None = the 7 ring cameras).
    """

    root: str
    sequences: list[str]
    out: str
    clip_len: int = 60
    stride: int | None = None
    shard_size: int = 1_000_000_000
    kind: str = "clips"
    dataset: str = "kitti"
    split: str | None = None
    cameras: list[str] | None = None

    def resolved(self) -> dict:
        stride = self.stride or self.clip_len
        return {"dataset": self.dataset, "root": str(Path(self.root).resolve()), "split": self.split,
                "sequences": list(self.sequences), "cameras": self.cameras, "clip_len": self.clip_len, "stride": stride,
                "shard_size": self.shard_size, "kind": self.kind}

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"shard kind must be one of {KINDS}, got {self.kind!r}")
        if self.dataset not in DATASETS:
            raise ConfigError(f"dataset must be one of {DATASETS}, got {self.dataset!r}")
        if (self.dataset == "argoverse") != (self.split is not None):
            raise ConfigError("an Argoverse shard set needs a split (train, val or test); KITTI takes none")
        if self.dataset == "kitti" and self.cameras is not None:
            raise ConfigError("KITTI shards have one camera (image_2); cameras= is for Argoverse")
        if self.clip_len < 1 or (self.stride is not None and self.stride < 1):
            raise ConfigError("clip_len and stride must be >= 1")
        if self.kind == "sequences" and self.stride not in (None, self.clip_len):
            raise ConfigError("sequence shards need stride == clip_len (chunks share their boundary frame)")
        if self.clip_len > 999:
            raise ConfigError("clip_len must be < 1000 (3-digit frame members)")
        if shard_name_problem(f"{Path(self.out).name}-000000.tar"):
            raise ConfigError(f"output folder {self.out}: its name starts every shard file name, so it must be "
                              f"letters, digits, '.', '_' or '-' (not starting with '.' or '-')")


def write_shards(cfg: WriteConfig, overwrite: bool = False, progress: bool = True, log=None) -> dict:
    """Write (or resume writing) a shard set; returns the manifest. ``log`` gets notes (stderr)."""
    cfg.validate()
    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    created = cfg.resolved()
    done = _resume_state(out, created, overwrite)
    if done.get("complete"):
        log(f"{out / MANIFEST}: already complete ({len(done['clips'])} clips)")
        return done
    seqs = open_sources(cfg)
    plans, seq_info, notes = [], {}, []
    for s, seq in seqs.items():
        p, note = plan_clips(len(seq), s, cfg.clip_len, created["stride"], cfg.kind)
        plans += p
        seq_info[s] = {"num_frames": len(seq), "labeled": seq.labeled, "num_clips": len(p),
                       "source": str(seq.folder), "cameras": camera_records(seq),
                       "Tr": np.asarray(seq.lidar_to_reference).tolist()}
        if note:
            notes.append(note)
            log(note)
    clips = [ClipEntry.from_dict(c) for c in done["clips"]]
    shards = list(done["shards"])
    if [c.key for c in clips] != [p.key for p in plans[:len(clips)]]:
        raise DataFormatError(out / PARTIAL_MANIFEST, "the finished clips do not match the plan; use --overwrite")
    base = out.name
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": cfg.kind,
                "clip_len": cfg.clip_len, "stride": created["stride"], "created": created,
                "sequences": seq_info, "notes": notes, "shards": shards, "clips": []}
    todo = plans[len(clips):]
    bar = _progress(len(plans), len(clips), progress)
    current: _ShardFile | None = None

    def finish_shard() -> None:
        shards.append(current.close())
        clips.extend(current.clips)
        _atomic_json(out / PARTIAL_MANIFEST, {**manifest, "shards": shards, "clips": [c.as_dict() for c in clips]})

    for plan in todo:
        members = clip_members(seqs[plan.sequence], plan, seq_info[plan.sequence]["cameras"])
        size = sum(_BLOCK + _padded(len(b)) for _, b in members)
        if current is not None and current.clips and current.nbytes + size > cfg.shard_size:
            finish_shard()
            current = None
        if current is None:
            current = _ShardFile(out / f"{base}-{len(shards):06d}.tar")
        current.add_clip(plan.key, plan, members)
        bar.update(1)
    if current is not None:
        finish_shard()
    bar.close()
    manifest.update(shards=shards, clips=[c.as_dict() for c in clips])
    _atomic_json(out / MANIFEST, manifest)
    (out / PARTIAL_MANIFEST).unlink(missing_ok=True)
    return manifest


def open_sources(cfg: WriteConfig) -> dict[str, FrameSource]:
    """The sequences to write, by shard sequence id."""
    if cfg.dataset == "kitti":
        out = {}
        for s in cfg.sequences:
            seq = kitti.open_sequence(cfg.root, s)
            if not seq.has_images:
                raise DataFormatError(seq.folder / "image_2", "image_2 folder not found")
            out[s] = KittiSource(seq)
        return out
    from dvlo4d.data.argoverse import RING_CAMERAS, ArgoverseLog, list_logs

    logs = list_logs(cfg.root, cfg.split)
    ids = {f"{i:02d}": log for i, log in enumerate(logs)}
    by_name = {log.name: i for i, log in ids.items()}
    wanted = list(cfg.sequences) or list(ids)
    unknown = [s for s in wanted if s not in ids and s not in by_name]
    if unknown:
        raise ConfigError(f"{cfg.root} ({cfg.split}): no log {', '.join(unknown)}; the split has {len(ids)} logs, "
                          f"indices 00-{len(ids) - 1:02d} in log-id order")
    chosen = [s if s in ids else by_name[s] for s in wanted]
    cameras = list(cfg.cameras or RING_CAMERAS)
    return {s: ArgoverseLog(ids[s], seq=s, cameras=cameras) for s in chosen}


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="clip", desc="shards", disable=not enabled, file=sys.stderr)


def _resume_state(out: Path, created: dict, overwrite: bool) -> dict:
    """Finished shards/clips of an earlier run with the same config; removes stale temporaries."""
    base = out.name
    stale = list(out.glob(f"{base}-*.tar.tmp"))
    if overwrite:
        stale += list(out.glob(f"{base}-*.tar")) + [out / MANIFEST, out / PARTIAL_MANIFEST]
    for p in stale:
        p.unlink(missing_ok=True)
    for name, complete in ((MANIFEST, True), (PARTIAL_MANIFEST, False)):
        path = out / name
        if not path.is_file():
            continue
        old = json.loads(path.read_text())
        if old.get("created") != created:
            raise ConfigError(f"{path}: written with a different config {old.get('created')}; "
                              f"pass --overwrite to replace it")
        return {**old, "complete": complete} if complete else old
    if list(out.glob(f"{base}-*.tar")):
        raise ConfigError(f"{out}: holds shards but no manifest; pass --overwrite to replace them")
    return {"shards": [], "clips": []}


# ----------------------------------------------------------------------------- manifest checks


def shard_name_problem(name: str) -> str | None:
    """None for a plain shard file name, else why it is not one: the name is joined to the set's
    folder (or URL, or ``pipe:`` command), so it must not leave it or carry shell syntax."""
    if not _SHARD_NAME_RE.match(name) or ".." in name:
        return (f"{name!r} is not a plain file name (letters, digits, '.', '_', '-'; not starting with '.' or '-'; "
                f"no '/', no '..', no spaces or shell characters)")
    return None


_JSON_KINDS: dict[str, type | tuple[type, ...]] = {
    "an object": dict, "a list": list, "a string": str, "an integer": int, "a boolean": bool, "a number": (int, float),
}


def _is(value: object, kind: str) -> bool:
    """Whether a JSON value is of ``kind`` (a key of :data:`_JSON_KINDS`; true/false are no numbers)."""
    if kind in ("an integer", "a number") and isinstance(value, bool):
        return False
    return isinstance(value, _JSON_KINDS[kind])


class _ManifestCheck:
    """Type checks of a parsed manifest: a wrong JSON type or a missing field is a
    :class:`DataFormatError` naming the manifest file and the field (e.g. ``clips[3].offset``)."""

    def __init__(self, path: str | os.PathLike):
        self.path = path

    def fail(self, where: str, problem: str) -> NoReturn:
        raise DataFormatError(self.path, f"{where}: {problem}")

    def value(self, value: object, kind: str, where: str) -> object:
        if not _is(value, kind):
            self.fail(where, f"must be {kind}, got {type(value).__name__} {json.dumps(value)[:60]}")
        return value

    def field(self, record: dict, key: str, kind: str, where: str, optional: bool = False) -> object:
        if key not in record:
            if not optional:
                self.fail(f"{where}.{key}" if where else key, "missing")
            return None
        return self.value(record[key], kind, f"{where}.{key}" if where else key)

    def matrix(self, record: dict, key: str, shape: tuple[int, int], where: str) -> None:
        rows = self.field(record, key, "a list", where)
        if len(rows) != shape[0] or not all(isinstance(r, list) and len(r) == shape[1] and all(_is(v, "a number")
                                                                                              for v in r) for r in rows):
            self.fail(f"{where}.{key}", f"must be a {shape[0]} x {shape[1]} list of numbers")

    def manifest(self, m: object, version: int) -> None:
        self.value(m, "an object", "the manifest")
        for key, kind in (("kind", "a string"), ("clip_len", "an integer"), ("sequences", "an object"),
                          ("shards", "a list"), ("clips", "a list")):
            self.field(m, key, kind, "")
        self.field(m, "created", "an object", "", optional=True)
        self.field(m, "notes", "a list", "", optional=True)
        for seq, info in m["sequences"].items():
            self.sequence(seq, info, version)
        for i, shard in enumerate(m["shards"]):
            self.shard(shard, f"shards[{i}]")
        for i, clip in enumerate(m["clips"]):
            self.clip(clip, f"clips[{i}]")

    def sequence(self, seq: str, info: object, version: int) -> None:
        where = f"sequences[{seq!r}]"
        if not _SEQ_RE.match(seq):
            self.fail(where, "the sequence id must be letters, digits or '-' (it names output files)")
        self.value(info, "an object", where)
        self.field(info, "num_frames", "an integer", where)
        self.field(info, "labeled", "a boolean", where)
        self.matrix(info, "Tr", (4, 4), where)
        if version == 1:
            self.matrix(info, "P2", (3, 4), where)
            return
        for k, cam in enumerate(self.field(info, "cameras", "a list", where)):
            at = f"{where}.cameras[{k}]"
            self.value(cam, "an object", at)
            self.field(cam, "name", "a string", at)
            self.matrix(cam, "lidar_to_image", (3, 4), at)
            if self.field(cam, "image_ext", "a string", at) not in ("png", "jpg"):
                self.fail(f"{at}.image_ext", f"must be 'png' or 'jpg', got {cam['image_ext']!r}")
            size = self.field(cam, "image_size", "a list", at, optional=True)
            if size is not None and (len(size) != 2 or not all(_is(v, "an integer") for v in size)):
                self.fail(f"{at}.image_size", f"must be [height, width] integers, got {size}")

    def shard(self, shard: object, where: str) -> None:
        self.value(shard, "an object", where)
        problem = shard_name_problem(self.field(shard, "name", "a string", where))
        if problem:
            self.fail(f"{where}.name", f"{problem}: refused")
        self.field(shard, "num_clips", "an integer", where)
        self.field(shard, "bytes", "an integer", where, optional=True)

    def clip(self, clip: object, where: str) -> None:
        self.value(clip, "an object", where)
        for key in ("key", "shard", "sequence"):
            self.field(clip, key, "a string", where)
        for key in ("first_frame", "num_frames", "offset", "bytes"):
            self.field(clip, key, "an integer", where)
        for j, member in enumerate(self.field(clip, "members", "a list", where)):
            if not (isinstance(member, list) and len(member) == 3 and _is(member[0], "a string")
                    and _is(member[1], "an integer") and _is(member[2], "an integer")):
                self.fail(f"{where}.members[{j}]", f"must be [suffix, offset, size], got {json.dumps(member)[:60]}")
        crc = self.field(clip, "crc32", "a list", where, optional=True)
        if crc is not None and not all(_is(c, "an integer") for c in crc):
            self.fail(f"{where}.crc32", "must be a list of integers")


# ----------------------------------------------------------------------------- reader


class ShardSet:
    """A written shard set: the validated manifest and random access to clips and frames."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            partial = (self.root / PARTIAL_MANIFEST).is_file()
            hint = (" (writing was interrupted; re-run the same `dvlo4d shards` command)" if partial else
                    f": no shard set in {self.root}; write one with `dvlo4d shards --kitti-root DATA --sequences "
                    f"00-03 --out {self.root}` (training clips; add `--kind sequences` for evaluation and "
                    f"validation), DATA a KITTI folder or a `dvlo4d synth` world")
            raise DataFormatError(path, f"manifest not found{hint}")
        self._load(path.read_text(), path)

    def _load(self, text: str, path: str | os.PathLike) -> None:
        """Parse and validate the manifest ``text`` read from ``path`` (also used by remote sets):
        every field of its JSON type (:class:`_ManifestCheck`), shard names plain file names and
        sequence ids plain ids, so no entry reaches outside the set's folder (or into a command)."""
        try:
            self.manifest = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataFormatError(path, f"not valid JSON ({exc})") from None
        if not isinstance(self.manifest, dict):
            raise DataFormatError(path, f"the manifest must be a JSON object, got {type(self.manifest).__name__}")
        fmt, version = self.manifest.get("format"), self.manifest.get("format_version")
        if fmt != FORMAT or not _is(version, "an integer") or version not in READABLE_VERSIONS:
            raise DataFormatError(path, f"not a {FORMAT} manifest of version {READABLE_VERSIONS} (format {fmt!r} v{version})")
        _ManifestCheck(path).manifest(self.manifest, version)
        if version == 1:  # single camera: image_2 with P2 @ Tr
            for info in self.manifest["sequences"].values():
                l2i = np.asarray(info["P2"], np.float64) @ np.asarray(info["Tr"], np.float64)
                info["cameras"] = [{"name": "image_2", "lidar_to_image": l2i.tolist(), "image_ext": "png"}]
        self.clips = [ClipEntry.from_dict(c) for c in self.manifest["clips"]]
        self._check(path)
        self._by_sequence: dict[str, list[ClipEntry]] = {}
        for c in sorted(self.clips, key=lambda c: (c.sequence, c.first_frame)):
            self._by_sequence.setdefault(c.sequence, []).append(c)

    def _check(self, path: Path) -> None:
        shards = {s["name"]: s for s in self.manifest["shards"]}
        self._check_shard_files(shards)
        counts: dict[str, int] = {}
        for c in self.clips:
            if c.shard not in shards:
                raise DataFormatError(path, f"clip {c.key} names shard {c.shard}, which the manifest does not list")
            if c.sequence not in self.manifest["sequences"]:
                raise DataFormatError(path, f"clip {c.key} belongs to unlisted sequence {c.sequence}")
            counts[c.shard] = counts.get(c.shard, 0) + 1
        for name, s in shards.items():
            if counts.get(name, 0) != s["num_clips"]:
                raise DataFormatError(path, f"shard {name}: manifest lists {counts.get(name, 0)} clips, "
                                            f"says {s['num_clips']}")

    def _check_shard_files(self, shards: dict[str, dict]) -> None:
        """Every shard the manifest lists exists, is not empty and has the size the manifest
        recorded (``shards``: name -> manifest record)."""
        for name, info in shards.items():
            shard = self.root / name
            if not shard.is_file():
                raise DataFormatError(shard, "shard listed in the manifest is missing")
            size = shard.stat().st_size
            if size == 0:
                raise DataFormatError(shard, "empty shard (0 bytes); re-write the set with `dvlo4d shards --overwrite`")
            if "bytes" in info and size != int(info["bytes"]):
                raise DataFormatError(shard, f"{size} bytes, the manifest says {int(info['bytes'])}: the shard was "
                                             f"changed, truncated or replaced after writing; re-write the set with "
                                             f"`dvlo4d shards --overwrite`")

    def _read_bytes(self, shard: str, offset: int, size: int) -> bytes:
        """``size`` bytes of shard ``shard`` from byte ``offset`` (remote sets override this)."""
        return _read_range(self.root / shard, offset, size)

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def clip_len(self) -> int:
        return int(self.manifest["clip_len"])

    def cameras(self, sequence: str) -> list[CameraModel]:
        """The cameras of a sequence, in the order of the network's camera axis."""
        return [CameraModel(c["name"], np.asarray(c["lidar_to_image"], np.float64))
                for c in self.sequences[sequence]["cameras"]]

    @property
    def num_cameras(self) -> int:
        """N_c, the same for every sequence of the set (else a DataFormatError)."""
        counts = {len(v["cameras"]) for v in self.sequences.values()}
        if len(counts) != 1:
            raise DataFormatError(self.root / MANIFEST, f"sequences with different camera counts {sorted(counts)}")
        return counts.pop()

    @property
    def sequences(self) -> dict[str, dict]:
        return self.manifest["sequences"]

    def shard_paths(self) -> list[Path]:
        return [self.root / s["name"] for s in self.manifest["shards"]]

    def clips_of(self, sequences: list[str]) -> list[ClipEntry]:
        """Clips of the given sequences, sorted by key; a sequence not in the set is an error."""
        missing = [s for s in sequences if s not in self.sequences]
        if missing:
            raise DataFormatError(self.root / MANIFEST, f"sequence(s) {', '.join(missing)} not in this shard set "
                                                        f"(it has {', '.join(sorted(self.sequences))})")
        wanted = set(sequences)
        return sorted((c for c in self.clips if c.sequence in wanted), key=lambda c: c.key)

    def read_clip(self, entry: ClipEntry, start: int = 0, stop: int | None = None) -> RawClip:
        """Frames ``start .. stop-1`` (clip positions) of a clip: one seek, one contiguous read."""
        stop = entry.num_frames if stop is None else stop
        if not 0 <= start < stop <= entry.num_frames:
            raise ValueError(f"frames {start}..{stop - 1} are not in clip {entry.key} of {entry.num_frames} frames")
        info = self.sequences[entry.sequence]
        labeled = bool(info["labeled"])
        exts = tuple(c["image_ext"] for c in info["cameras"])
        names = [s for p in range(start, stop) for s in frame_suffixes(p, labeled, exts)]
        crcs = entry.crc32 or (None,) * len(entry.members)
        table = {s: (o, n, c) for (s, o, n), c in zip(entry.members, crcs)}
        path = self.root / entry.shard
        missing = [s for s in names if s not in table]
        if missing:
            raise DataFormatError(path, f"member {entry.key}.{missing[0]} is not in the manifest")
        lo = table[names[0]][0] - _BLOCK
        hi = table[names[-1]][0] + table[names[-1]][1]
        blob = self._read_bytes(entry.shard, lo, hi - lo)
        data = {s: _member(blob, lo, path, entry.key, s, *table[s]) for s in names}
        where = f"{path}:{entry.key}"
        scans = [kitti.decode_velodyne(data[f"{p:03d}.bin"], f"{where}.{p:03d}.bin") for p in range(start, stop)]
        images = [[self._image(data[image_suffix(p, k, e)], info["cameras"][k], f"{where}.{image_suffix(p, k, e)}")
                   for k, e in enumerate(exts)] for p in range(start, stop)]
        rel = None
        if labeled:
            rel = np.stack([_decode_pose(data[f"{p:03d}.pose.npy"], f"{where}.{p:03d}.pose.npy")
                            for p in range(start + 1, stop)]) if stop - start > 1 else np.zeros((0, 4, 4))
        idx = np.arange(entry.first_frame + start, entry.first_frame + stop, dtype=np.int64)
        l2i = np.stack([c.lidar_to_image for c in self.cameras(entry.sequence)])
        return RawClip(entry.key, entry.sequence, idx, scans, images, rel, l2i, np.asarray(info["Tr"], np.float64))

    @staticmethod
    def _image(raw: bytes, camera: dict, where: str) -> np.ndarray:
        image = kitti.decode_image(raw, where)
        _check_image_size(image, camera, where)
        return image

    def sequence_clips(self, sequence: str) -> list[ClipEntry]:
        """The chunks of a sequence shard set in frame order (checked to chain without gaps)."""
        chunks = self._by_sequence.get(sequence, [])
        expect = 0
        for c in chunks:
            if c.first_frame != expect:
                raise DataFormatError(self.root / MANIFEST, self._not_whole(sequence)
                                      or f"sequence {sequence}: chunk {c.key} starts at frame {c.first_frame}, "
                                         f"expected {expect}")
            expect = c.first_frame + c.num_pairs
        frames = self.sequences[sequence]["num_frames"]
        if chunks and expect != frames - 1:
            raise DataFormatError(self.root / MANIFEST, self._not_whole(sequence)
                                  or f"sequence {sequence}: chunks end at frame {expect}, the sequence has {frames} frames")
        return chunks

    def _not_whole(self, sequence: str) -> str | None:
        """The message for reading a clip shard set as whole sequences (None for a sequences set)."""
        if self.manifest.get("kind") != "clips":
            return None
        return (f"these are clip shards (training clips of {self.clip_len} pairs, `dvlo4d shards --kind clips`), "
                f"which do not hold sequence {sequence} whole; evaluation and validation read whole sequences: "
                f"write them with `dvlo4d shards --kitti-root DATA --sequences {sequence} --out OUT "
                f"--kind sequences` and pass that folder")

    def read_frames(self, sequence: str, first: int, last: int) -> RawClip:
        """Frames ``first .. last`` (inclusive) of a ``sequences`` shard set, across chunks."""
        parts = []
        for c in self.sequence_clips(sequence):
            lo, hi = max(first, c.first_frame), min(last, c.first_frame + c.num_pairs)
            if lo <= hi:
                parts.append(self.read_clip(c, lo - c.first_frame, hi - c.first_frame + 1))
        if not parts:
            raise ValueError(f"frames {first}..{last} are not in sequence {sequence}")
        return _concat(parts, f"{sequence}_{first:06d}")


def _concat(parts: list[RawClip], key: str) -> RawClip:
    """Join consecutive stretches of one sequence (a part may repeat the previous part's last frame)."""
    out = parts[0]
    for p in parts[1:]:
        skip = 1 if p.frame_index[0] == out.frame_index[-1] else 0
        rel = None if out.rel_poses is None else np.concatenate([out.rel_poses, p.rel_poses])
        out = RawClip(out.key, out.sequence, np.concatenate([out.frame_index, p.frame_index[skip:]]),
                      out.scans + p.scans[skip:], out.images + p.images[skip:], rel, out.lidar_to_image, out.Tr)
    return RawClip(key, out.sequence, out.frame_index, out.scans, out.images, out.rel_poses, out.lidar_to_image, out.Tr)


def _read_range(path: Path, offset: int, size: int) -> bytes:
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read(size)
    except OSError as exc:
        raise DataFormatError(path, f"cannot read ({exc.strerror})") from None


def _member(blob: bytes, base: int, path: Path, key: str, suffix: str, offset: int, size: int,
            crc: int | None = None) -> bytes:
    """The data of one member, after checking its tar header names it and has its size, and its
    CRC-32 (when the manifest has one)."""
    head = blob[offset - _BLOCK - base: offset - base]
    data = blob[offset - base: offset - base + size]
    where = f"{path}:{key}.{suffix}"
    if len(head) < _BLOCK or len(data) < size:
        raise DataFormatError(where, f"truncated member ({len(data)} of {size} bytes)")
    try:
        info = tarfile.TarInfo.frombuf(head, "utf-8", "surrogateescape")
    except tarfile.HeaderError as exc:
        raise DataFormatError(where, f"bad tar header ({exc})") from None
    if info.name != f"{key}.{suffix}" or info.size != size:
        raise DataFormatError(where, f"tar header says {info.name!r} of {info.size} bytes: manifest mismatch")
    if crc is not None and zlib.crc32(data) != crc:
        raise DataFormatError(where, f"CRC-32 {zlib.crc32(data):08x} differs from the manifest's {crc:08x}: corrupt member")
    return data


def _decode_pose(raw: bytes, where: str) -> np.ndarray:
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


def iter_clip_keys(root: str | os.PathLike) -> Iterator[str]:
    """Keys of the samples in the shards, in tar order, by reading the tar headers (a check that
    the shards and the manifest agree, independent of the offsets)."""
    for path in ShardSet(root).shard_paths():
        with tarfile.open(path, "r") as tar:
            last = None
            for member in tar:
                key = member.name.split(".", 1)[0]
                if key != last:
                    yield key
                    last = key
