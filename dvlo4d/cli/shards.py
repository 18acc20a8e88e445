"""``dvlo4d shards``: write webdataset clip shards (and ``manifest.json``) from a KITTI odometry
folder (``--kitti-root``) or Argoverse-1 tracking logs (``--argoverse-root`` and ``--split``).

Argoverse logs of a split are indexed 00, 01, ... in log-id order (the manifest records which
log each index is); ``--sequences`` picks indices ("00-23") or log ids, all logs by default.

``--kind clips`` (training): clips of ``clip_len + 1`` frames every ``stride`` frames.
``--kind sequences`` (validation/test): every sequence in chunks of ``clip_len`` pairs, the last
one shorter, so a sequence streams in order without the KITTI folder.
Re-running the same command resumes after the last complete shard.
"""

from __future__ import annotations

import argparse
import json

from dvlo4d.cli.help import command_parser


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.data.kitti import parse_sequence_list
    from dvlo4d.data.shards import WriteConfig, parse_size, write_shards
    from dvlo4d.errors import ConfigError

    if (args.kitti_root is None) == (args.argoverse_root is None):
        raise ConfigError("give exactly one of --kitti-root and --argoverse-root")
    if args.argoverse_root is not None and args.split is None:
        raise ConfigError("--argoverse-root needs --split train|val|test")
    if args.kitti_root is not None and not args.sequences:
        raise ConfigError("--kitti-root needs --sequences, e.g. 00-06")
    try:
        sequences = parse_sequence_list(args.sequences) if args.sequences else []
        shard_size = parse_size(args.shard_size)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    kitti_data = args.kitti_root is not None
    cfg = WriteConfig(
        args.kitti_root if kitti_data else args.argoverse_root,
        sequences,
        args.out,
        args.clip_len,
        args.stride,
        shard_size,
        args.kind,
        dataset="kitti" if kitti_data else "argoverse",
        split=None if kitti_data else args.split,
        cameras=args.cameras.split(",") if args.cameras else None,
    )
    manifest = write_shards(cfg, overwrite=args.overwrite, progress=not args.no_progress)
    summary = {
        "out": args.out,
        "kind": manifest["kind"],
        "shards": len(manifest["shards"]),
        "clips": len(manifest["clips"]),
        "bytes": sum(s["bytes"] for s in manifest["shards"]),
        "sequences": {
            s: {
                "num_frames": v["num_frames"],
                "num_clips": v["num_clips"],
                "source": v["source"],
                "cameras": len(v["cameras"]),
            }
            for s, v in manifest["sequences"].items()
        },
        "notes": manifest["notes"],
    }
    print(json.dumps(summary, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(
        sub,
        "shards",
        help="write webdataset clip shards from KITTI or Argoverse",
        description=__doc__,
        examples=(
            "dvlo4d shards --kitti-root /data/kitti --sequences 00-06 --out shards/kitti_train",
            "dvlo4d shards --kitti-root /data/kitti --sequences 07-10 --out shards/kitti_val --kind sequences",
            "dvlo4d shards --kitti-root data/synth --sequences 00-03 --out shards/synth_tiny_train --clip-len 8",
            "dvlo4d shards --argoverse-root /data/argoverse --split val --kind sequences --out shards/argoverse_val",
        ),
    )
    p.add_argument(
        "--kitti-root",
        help="KITTI odometry root with sequences/ and poses/ (default: none; give this or --argoverse-root)",
    )
    p.add_argument(
        "--argoverse-root",
        help="Argoverse-1 tracking root with train1..4/, val/, test/ (default: none; give this or --kitti-root)",
    )
    p.add_argument(
        "--split",
        choices=("train", "val", "test"),
        help="Argoverse split (default: none; required with --argoverse-root)",
    )
    p.add_argument("--cameras", help="Argoverse cameras to keep, comma-separated (default: the 7 ring cameras)")
    p.add_argument(
        "--sequences",
        help='KITTI ids ("00-06", "07,09"; required with --kitti-root); Argoverse log indices or ids (default: all logs)',
    )
    p.add_argument("--out", required=True, help="output folder shards/NAME (shards NAME-000000.tar, ...)")
    p.add_argument("--clip-len", type=int, default=60, help="frame pairs per clip")
    p.add_argument(
        "--clip-stride",
        "--stride",
        dest="stride",
        type=int,
        default=None,
        help="frames between training clip starts (default: --clip-len, clips do not overlap); a "
        "smaller stride gives overlapping clips, ~clip_len/stride times the storage, e.g. so that "
        "the global batch divides the clip count (docs/TRAINING.md)",
    )
    p.add_argument("--shard-size", default="1GB", help="target shard size, a clip is never split")
    p.add_argument(
        "--kind",
        choices=("clips", "sequences"),
        default="clips",
        help="clips for training, sequences for validation/test",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing or different shard set")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
