"""``dvlo4d evaluate``: run a checkpoint over whole sequences and score it like the paper."""

from __future__ import annotations

import argparse
from pathlib import Path

from dvlo4d.cli.help import at_least, command_parser, resolve_device
from dvlo4d.cli.metrics import add_baselines_option


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.data.kitti import parse_sequence_list
    from dvlo4d.data.shards import ShardSet
    from dvlo4d.errors import ConfigError
    from dvlo4d.evaluation.evaluate import detect_protocol, evaluate
    from dvlo4d.evaluation.report import format_table

    if args.sequences:
        sequences = parse_sequence_list(args.sequences)
    else:  # a shard set: all its sequences; a KITTI root: the paper's 07-10
        sequences = sorted(ShardSet(args.shards).sequences) if args.shards else parse_sequence_list("07-10")
    protocol = args.protocol or detect_protocol(args.shards)
    out = Path(args.out)
    if out.exists() and not out.is_dir() or any(p.exists() and not p.is_dir() for p in out.parents):
        # found now, not after the whole inference: a file where the output folder must be
        raise ConfigError(f"--out {out}: {'it' if out.exists() else 'a part of its path'} is a file, not a folder")
    methods = evaluate(
        args.ckpt,
        sequences,
        args.out,
        kitti_root=args.kitti_root,
        shards=args.shards,
        setting=args.setting,
        noise_sigma=args.noise_sigma,
        baselines=args.baselines,
        device=resolve_device(args.device),
        progress=not args.no_progress,
        protocol=protocol,
        trust_checkpoint=args.trust_checkpoint,
        threads=args.threads,
    )
    print(format_table(methods, protocol))
    print(f"\nwritten to {args.out}: poses/, metrics.json, metrics.csv, table.md, plots/")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(
        sub,
        "evaluate",
        help="evaluate a checkpoint on whole sequences",
        description=__doc__,
        examples=(
            "dvlo4d evaluate --ckpt runs/tiny/checkpoints/last.ckpt --shards shards/synth_tiny_val --out eval_tiny",
            "dvlo4d evaluate --ckpt runs/kitti_paper/checkpoints/last.ckpt --kitti-root /data/kitti --sequences 07-10 --out eval",
            "dvlo4d evaluate --ckpt runs/kitti_paper/checkpoints/last.ckpt --shards shards/kitti_val --out eval_5hz --setting 5hz",
            "dvlo4d evaluate --ckpt runs/kitti_paper/checkpoints/last.ckpt --shards shards/kitti_val --out eval_noise --setting noise --noise-sigma 0.02",
            "dvlo4d evaluate --ckpt runs/tiny/checkpoints/last.ckpt --shards shards/synth_tiny_val --out eval_all --baselines all",
        ),
    )
    p.add_argument("--ckpt", required=True, help="checkpoint (.ckpt) written by dvlo4d fit")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--kitti-root", help="KITTI odometry root with sequences/ and poses/ (give this or --shards)")
    src.add_argument(
        "--shards", help="a sequences shard set written by dvlo4d shards --kind sequences (give this or --kitti-root)"
    )
    p.add_argument(
        "--sequences",
        default=None,
        help="e.g. 07-10 or 09,10 (default: every sequence of --shards; 07-10 of --kitti-root)",
    )
    p.add_argument(
        "--protocol",
        choices=["kitti", "argoverse"],
        default=None,
        help="table layout: KITTI t_rel/r_rel or Argoverse ATE/RPE (default: from the shards' dataset)",
    )
    p.add_argument("--out", required=True, help="output folder (poses/, metrics.json, metrics.csv, table.md, plots/)")
    p.add_argument("--setting", default="10hz", choices=["10hz", "5hz", "noise"], help="robustness setting (Table V)")
    p.add_argument(
        "--noise-sigma",
        type=float,
        default=None,
        help="LiDAR noise sigma in metres for --setting noise (default: 0.02)",
    )
    add_baselines_option(
        p,
        "reference rows beside the network's, comma-separated from zero-motion,mean-velocity,"
        "kiss-icp, or all, or none (default: zero-motion,mean-velocity; kiss-icp needs "
        "pip install 'dvlo4d[baselines]')",
        default="zero-motion,mean-velocity",
    )
    p.add_argument(
        "--device", default="auto", help="torch device: auto (cuda if there is one, else cpu), cpu, cuda, cuda:1, ..."
    )
    p.add_argument(
        "--threads",
        type=at_least(0),
        default=0,
        help="torch CPU threads, 0 = the rule of dvlo4d/runtime/threads.py (model size and free cores; tiny models get 1)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="load a checkpoint that needs full unpickling (it can run code from the file); only for files you trust",
    )
    p.set_defaults(func=_run)
