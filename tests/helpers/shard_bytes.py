"""Byte-level damage to shard files: a copied folder, a tar's members, a flipped byte, where a
clip's member lies."""

from __future__ import annotations

import shutil
import tarfile
from pathlib import Path

from dvlo4d.data import shards as S


def copy_folder(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def tar_members(tar_path: Path) -> dict[str, bytes]:
    with tarfile.open(tar_path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar}


def flip_byte(path: Path, offset: int, mask: int = 0x40) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([byte ^ mask]))


def clip_member(shards: S.ShardSet, key: str, suffix: str) -> tuple[Path, int, int]:
    entry = next(c for c in shards.clips if c.key == key)
    _, offset, size = next(m for m in entry.members if m[0] == suffix)
    return shards.root / entry.shard, offset, size
