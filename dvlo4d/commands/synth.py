"""``dvlo4d synth``: write synthetic sequences in the KITTI odometry layout (needs the
``synth`` extra: ``pip install dvlo4d[synth]``)."""
from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.data.kitti import parse_sequence_list
    from dvlo4d.data.synth import generate_dataset

    dynamic = {"on": True, "off": False, "style": None}[args.dynamic]
    folders = generate_dataset(args.out, args.preset, parse_sequence_list(args.sequences), args.frames, args.seed,
                               dynamic_objects=dynamic, style=args.style, progress=not args.quiet)
    for folder in folders:
        print(folder)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="write a synthetic KITTI-layout dataset", description=__doc__)
    p.add_argument("--out", required=True, help="output root (gets sequences/ and poses/)")
    p.add_argument("--preset", choices=("tiny", "kitti"), default="tiny",
                   help="sensor sizes: tiny (32 beams x 512, 192 x 64 px) or kitti (HDL-64E, 1241 x 376)")
    p.add_argument("--sequences", default="00", help="ids, e.g. 00,01 or 00-03 (default: 00)")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="world seed; each sequence id gets its own sub-seed")
    p.add_argument("--dynamic", choices=("style", "on", "off"), default="style",
                   help="moving vehicles: the sequence style's default, always, or never")
    p.add_argument("--style", choices=("urban", "suburban", "boulevard"), default=None,
                   help="world character of every sequence (default: by id, 00 urban, 01 suburban, 02 boulevard, ...)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
