"""Clip shards: webdataset tar files of clips (KITTI, Argoverse, synthetic) and their manifest.

One module per job:

* :mod:`.format`: the format (its description, names and constants, :class:`ClipEntry`,
  :class:`RawClip`, member names and the codecs and checks of single members);
* :mod:`.plan`: which clips a set holds (:func:`plan_clips`) and a clip read straight from its
  dataset folder (:func:`read_source_clip`, :func:`read_kitti_clip`);
* :mod:`.writer`: ``dvlo4d shards`` (:class:`WriteConfig`, :func:`write_shards`), atomic and
  resumable;
* :mod:`.manifest`: the integrity checks of an untrusted manifest;
* :mod:`.reader`: :class:`ShardSet`, random access to the clips and frames of a written set.

The names that other modules and the tests use are importable from here; the rest from their
module.
"""

from dvlo4d.data.shards.format import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    PARTIAL_MANIFEST,
    ClipEntry,
    RawClip,
    clip_key,
    parse_size,
)
from dvlo4d.data.shards.plan import ClipPlan, plan_clips, read_kitti_clip, read_source_clip
from dvlo4d.data.shards.reader import ShardSet, iter_clip_keys
from dvlo4d.data.shards.writer import WriteConfig, clip_members, write_shards

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "PARTIAL_MANIFEST",
    "ClipEntry",
    "RawClip",
    "clip_key",
    "parse_size",
    "ClipPlan",
    "plan_clips",
    "read_source_clip",
    "read_kitti_clip",
    "ShardSet",
    "iter_clip_keys",
    "WriteConfig",
    "clip_members",
    "write_shards",
]
