"""``dvlo4d shards``: write a shard set (:mod:`.format`) from KITTI or Argoverse folders, and
resume an interrupted write.

Every shard is written whole or not at all (:func:`dvlo4d.runtime.files.atomic_write`: a
temporary file beside it, renamed when the shard is complete), so a killed write never leaves a
half tar under a shard's name. After every shard ``manifest.partial.json`` records the finished
shards and clips; ``manifest.json`` is written at the very end. Re-running the same command (the
same :meth:`WriteConfig.resolved`) continues after the last finished shard and writes the same
bytes as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import socket
import sys
import tarfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.data.shards.format import (
    BLOCK,
    FORMAT,
    FORMAT_VERSION,
    KINDS,
    MANIFEST,
    PARTIAL_MANIFEST,
    ClipEntry,
    check_image_size,
    encode_pose,
    image_ext,
    image_suffix,
    member_bytes,
    shard_name_problem,
)
from dvlo4d.data.shards.plan import ClipPlan, plan_clips
from dvlo4d.data.sources import FrameSource, KittiSource
from dvlo4d.errors import ConfigError, DataFormatError, DVLO4DError, RunLockedError
from dvlo4d.runtime.files import atomic_write, write_json

DATASETS = ("kitti", "argoverse")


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
        return {
            "dataset": self.dataset,
            "root": str(Path(self.root).resolve()),
            "split": self.split,
            "sequences": list(self.sequences),
            "cameras": self.cameras,
            "clip_len": self.clip_len,
            "stride": stride,
            "shard_size": self.shard_size,
            "kind": self.kind,
        }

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
            raise ConfigError(
                f"output folder {self.out}: its name starts every shard file name, so it must be "
                f"letters, digits, '.', '_' or '-' (not starting with '.' or '-')"
            )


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
        raise ConfigError(
            f"{cfg.root} ({cfg.split}): no log {', '.join(unknown)}; the split has {len(ids)} logs, "
            f"indices 00-{len(ids) - 1:02d} in log-id order"
        )
    chosen = [s if s in ids else by_name[s] for s in wanted]
    cameras = list(cfg.cameras or RING_CAMERAS)
    return {s: ArgoverseLog(ids[s], seq=s, cameras=cameras) for s in chosen}


def camera_records(source: FrameSource) -> list[dict]:
    """The manifest's description of a sequence's cameras (name, projection, image file type)."""
    if not source.cameras:
        raise DataFormatError(source.folder, "no camera")
    return [
        {
            "name": c.name,
            "lidar_to_image": np.asarray(c.lidar_to_image, np.float64).tolist(),
            "image_ext": image_ext(source.image_file(0, k)),
            "image_size": list(kitti.read_image(source.image_file(0, k)).shape[:2]),
        }  # (h, w) of frame 0
        for k, c in enumerate(source.cameras)
    ]


def clip_members(source: FrameSource, plan: ClipPlan, cameras: list[dict]) -> list[tuple[str, bytes]]:
    """The tar members (suffix, bytes) of one clip, read from the dataset folder and validated."""
    frames = range(plan.first_frame, plan.first_frame + plan.num_frames)
    labeled = source.labeled
    meta = {
        "sequence": plan.sequence,
        "first_frame": plan.first_frame,
        "num_frames": plan.num_frames,
        "frame_index": list(frames),
        "labeled": labeled,
        "cameras": cameras,
        "Tr": np.asarray(source.lidar_to_reference).tolist(),
    }
    members: list[tuple[str, bytes]] = [("meta.json", json.dumps(meta).encode())]
    rel = source.relative_poses(frames.start, frames.stop) if labeled else None
    for pos, frame in enumerate(frames):
        members.append((f"{pos:03d}.bin", source.scan_bytes(frame)))
        for k, cam in enumerate(cameras):
            path = source.image_file(frame, k)
            if image_ext(path) != cam["image_ext"]:
                raise DataFormatError(
                    path, f"camera {cam['name']}: a .{image_ext(path)} among .{cam['image_ext']} images"
                )
            image = path.read_bytes()
            check_image_size(kitti.decode_image(image, path), cam, path)
            members.append((image_suffix(pos, k, cam["image_ext"]), image))
        if labeled:
            members.append((f"{pos:03d}.pose.npy", encode_pose(np.eye(4) if pos == 0 else rel[pos - 1])))
    return members


class _ShardTar:
    """The tar of one shard being written; every clip added gets its manifest record."""

    def __init__(self, tar: tarfile.TarFile, name: str):
        self._tar, self.name = tar, name
        self.clips: list[ClipEntry] = []

    @property
    def nbytes(self) -> int:
        return self._tar.offset

    def add_clip(self, plan: ClipPlan, members: list[tuple[str, bytes]]) -> ClipEntry:
        start = self._tar.offset
        records, crcs = [], []
        for suffix, data in members:
            info = tarfile.TarInfo(f"{plan.key}.{suffix}")
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            header = self._tar.offset
            self._tar.addfile(info, io.BytesIO(data))
            records.append((suffix, header + BLOCK, len(data)))
            crcs.append(zlib.crc32(data))
        entry = ClipEntry(
            plan.key,
            self.name,
            plan.sequence,
            plan.first_frame,
            plan.num_frames,
            start,
            self._tar.offset - start,
            tuple(records),
            tuple(crcs),
        )
        self.clips.append(entry)
        return entry


@contextlib.contextmanager
def _shard_tar(path: Path) -> Iterator[_ShardTar]:
    """A shard tar that appears as ``path`` when the block ends without an exception (else
    nothing does)."""
    with atomic_write(path, "wb") as f, tarfile.open(fileobj=f, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        yield _ShardTar(tar, path.name)


def write_shards(
    cfg: WriteConfig, overwrite: bool = False, progress: bool = True, log: Callable[[str], None] | None = None
) -> dict:
    """Write (or resume writing) a shard set; returns the manifest. ``log`` gets notes (stderr)."""
    cfg.validate()
    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(cfg.out)
    new_folder = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    with writer_lock(out):
        try:
            return _write_shards(cfg, out, overwrite, progress, log)
        except DVLO4DError:
            if new_folder:  # a run that failed before writing leaves no empty shard folder behind
                with contextlib.suppress(OSError):
                    (out / WRITER_LOCK).unlink(missing_ok=True)
                    out.rmdir()  # only if nothing else is in it
            raise


WRITER_LOCK = ".shards.lock"  # in the output folder while a dvlo4d shards writes into it


@contextlib.contextmanager
def writer_lock(out: Path) -> Iterator[None]:
    """Hold ``out/.shards.lock`` (``flock``, released by the kernel when the process dies) while
    writing: a second ``dvlo4d shards`` into the same folder would delete the first one's
    temporary files as stale. Raises :class:`RunLockedError` (exit 73) when another holds it."""
    with open(out / WRITER_LOCK, "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise RunLockedError(
                f"{out}: another dvlo4d shards ({holder}) is writing into this folder; wait for it to end "
                f"(a later run resumes what it wrote) or choose another --out"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        yield


def _write_shards(cfg: WriteConfig, out: Path, overwrite: bool, progress: bool, log: Callable[[str], None]) -> dict:
    """:func:`write_shards` inside the folder's writer lock."""
    created = cfg.resolved()
    done = _resume_state(out, created, overwrite)
    if done.get("complete"):
        log(f"{out / MANIFEST}: already complete ({len(done['clips'])} clips)")
        return done
    seqs = open_sources(cfg)
    plans, seq_info, notes = [], {}, []
    for s, seq in seqs.items():
        p, note = plan_clips(len(seq), s, cfg.clip_len, created["stride"], cfg.kind)
        if not seq.labeled and p:
            note = (note + "; " if note else "") + (
                f"sequence {s} has no ground-truth poses (for KITTI: no poses/{s}.txt under the root): its shards "
                f"serve the online API only; dvlo4d fit refuses them for training and validation, and evaluate "
                f"cannot score them"
            )
        if note:
            notes.append(note)
            log(note)
        if not p:
            continue  # nothing written: the manifest lists only what it holds
        plans += p
        seq_info[s] = {
            "num_frames": len(seq),
            "labeled": seq.labeled,
            "num_clips": len(p),
            "source": str(seq.folder),
            "cameras": camera_records(seq),
            "Tr": np.asarray(seq.lidar_to_reference).tolist(),
        }
    if not plans:
        raise ConfigError(f"{cfg.root}: no clip to write for sequence(s) {', '.join(seqs)}: {'; '.join(notes)}")
    clips = [ClipEntry.from_dict(c) for c in done["clips"]]
    shards = list(done["shards"])
    if [c.key for c in clips] != [p.key for p in plans[: len(clips)]]:
        raise DataFormatError(out / PARTIAL_MANIFEST, "the finished clips do not match the plan; use --overwrite")
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": cfg.kind,
        "clip_len": cfg.clip_len,
        "stride": created["stride"],
        "created": created,
        "sequences": seq_info,
        "notes": notes,
        "shards": shards,
        "clips": [],
    }
    bar = _progress(len(plans), len(clips), progress)
    todo = ((p, clip_members(seqs[p.sequence], p, seq_info[p.sequence]["cameras"])) for p in plans[len(clips) :])
    clip = next(todo, None)
    while clip is not None:  # one shard: clips until the next one would pass cfg.shard_size
        path = out / f"{out.name}-{len(shards):06d}.tar"
        with _shard_tar(path) as shard:
            while clip is not None and (not shard.clips or shard.nbytes + _clip_bytes(clip[1]) <= cfg.shard_size):
                shard.add_clip(*clip)
                bar.update(1)
                clip = next(todo, None)
        shards.append({"name": path.name, "bytes": path.stat().st_size, "num_clips": len(shard.clips)})
        clips.extend(shard.clips)
        write_json(out / PARTIAL_MANIFEST, {**manifest, "shards": shards, "clips": [c.as_dict() for c in clips]})
    bar.close()
    manifest.update(shards=shards, clips=[c.as_dict() for c in clips])
    write_json(out / MANIFEST, manifest)
    (out / PARTIAL_MANIFEST).unlink(missing_ok=True)
    return manifest


def _clip_bytes(members: list[tuple[str, bytes]]) -> int:
    """The bytes a clip's members take in a tar."""
    return sum(member_bytes(len(data)) for _, data in members)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="clip", desc="shards", disable=not enabled, file=sys.stderr)


def _resume_state(out: Path, created: dict, overwrite: bool) -> dict:
    """Finished shards/clips of an earlier run with the same config; removes the temporary files
    a killed run left (:func:`atomic_write` names them ``.<file name>.<random>.tmp``)."""
    base = out.name
    stale = [
        p for p in out.glob(".*.tmp") if p.name.startswith((f".{base}-", f".{MANIFEST}.", f".{PARTIAL_MANIFEST}."))
    ]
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
            raise ConfigError(
                f"{path}: written with a different config {old.get('created')}; pass --overwrite to replace it"
            )
        return {**old, "complete": complete} if complete else old
    if list(out.glob(f"{base}-*.tar")):
        raise ConfigError(f"{out}: holds shards but no manifest; pass --overwrite to replace them")
    return {"shards": [], "clips": []}
