"""``dvlo4d shards``: write webdataset clip shards (and ``manifest.json``) from a KITTI folder.

``--kind clips`` (training): clips of ``clip_len + 1`` frames every ``stride`` frames.
``--kind sequences`` (validation/test): every sequence in chunks of ``clip_len`` pairs, the last
one shorter, so a sequence streams in order without the KITTI folder.
Re-running the same command resumes after the last complete shard.
"""
from __future__ import annotations

import argparse
import json


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.data.kitti import parse_sequence_list
    from dvlo4d.data.shards import WriteConfig, parse_size, write_shards
    from dvlo4d.errors import ConfigError

    try:
        sequences = parse_sequence_list(args.sequences)
        shard_size = parse_size(args.shard_size)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    cfg = WriteConfig(args.kitti_root, sequences, args.out, args.clip_len, args.stride, shard_size, args.kind)
    manifest = write_shards(cfg, overwrite=args.overwrite, progress=not args.no_progress)
    summary = {
        "out": args.out,
        "kind": manifest["kind"],
        "shards": len(manifest["shards"]),
        "clips": len(manifest["clips"]),
        "bytes": sum(s["bytes"] for s in manifest["shards"]),
        "sequences": {s: {"num_frames": v["num_frames"], "num_clips": v["num_clips"]}
                      for s, v in manifest["sequences"].items()},
        "notes": manifest["notes"],
    }
    print(json.dumps(summary, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("shards", help="write webdataset clip shards from a KITTI folder", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kitti-root", required=True, help="KITTI odometry root (with sequences/ and poses/)")
    p.add_argument("--sequences", required=True, help='sequence ids, e.g. "00-06" or "07,09"')
    p.add_argument("--out", required=True, help="output folder shards/NAME (shards NAME-000000.tar, ...)")
    p.add_argument("--clip-len", type=int, default=60, help="frame pairs per clip (default 60)")
    p.add_argument("--stride", type=int, default=None, help="frames between clip starts (default: clip-len)")
    p.add_argument("--shard-size", default="1GB", help="target shard size (default 1GB; a clip is never split)")
    p.add_argument("--kind", choices=("clips", "sequences"), default="clips",
                   help="clips for training, sequences for validation/test (default clips)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing or different shard set")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
