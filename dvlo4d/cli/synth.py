"""``dvlo4d synth``: write synthetic sequences in the KITTI odometry layout, or (multi-camera
presets ``ring-tiny``, ``ring``) as Argoverse-1 tracking logs ``OUT/SPLIT/synth-SEED-ID/``.

Needs the ``synth`` extra (the Embree ray caster): ``pip install dvlo4d[synth]``."""

from __future__ import annotations

import argparse

from dvlo4d.cli.help import at_least, command_parser


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.data.kitti import parse_sequence_list
    from dvlo4d.data.synth import generate_dataset, get_preset

    dynamic = {"on": True, "off": False, "style": None}[args.dynamic]
    layout = args.layout
    if layout is None:  # the preset's own layout
        layout = "argoverse" if get_preset(args.preset).multi_camera else "kitti"
    folders = generate_dataset(
        args.out,
        args.preset,
        parse_sequence_list(args.sequences),
        args.frames,
        args.seed,
        dynamic_objects=dynamic,
        style=args.style,
        progress=not args.no_progress,
        layout=layout,
        split=args.split,
    )
    for folder in folders:
        print(folder)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(
        sub,
        "synth",
        help="write a synthetic KITTI-layout (or Argoverse-layout) dataset",
        description=__doc__,
        examples=(
            "dvlo4d synth --out data/synth --preset tiny --sequences 00-03 --frames 300 --seed 0",
            "dvlo4d synth --out data/kitti_like --preset kitti --sequences 00 --frames 500",
            "dvlo4d synth --out data/ring --preset ring-tiny --sequences 00-01 --frames 100 --split val",
        ),
    )
    p.add_argument("--out", required=True, help="output root (KITTI: gets sequences/ and poses/; Argoverse: SPLIT/)")
    p.add_argument(
        "--preset",
        choices=("tiny", "kitti", "tunnel", "ring-tiny", "ring"),
        default="tiny",
        help="sensor sizes: tiny (32 beams x 512, 192 x 64 px) or kitti (HDL-64E, 1241 x 376); "
        "tunnel: the tiny sensors in a road tunnel (smooth walls the LiDAR cannot place along the "
        "track, panels and road marks the camera can; docs/DATA.md); "
        "multi-camera: ring-tiny (tiny LiDAR, 7 ring cameras of 96 x 60 px) or ring "
        "(HDL-64E, 7 ring cameras of 480 x 300 px)",
    )
    p.add_argument(
        "--layout",
        choices=("kitti", "argoverse"),
        default=None,
        help="output layout (default: kitti for single-camera presets, argoverse for multi-camera "
        "ones; the KITTI layout holds one camera only)",
    )
    p.add_argument("--split", default="val", help="Argoverse split folder, e.g. train1 or val (default: val)")
    p.add_argument("--sequences", default="00", help="ids, e.g. 00,01 or 00-03 (default: 00)")
    p.add_argument("--frames", type=at_least(2), default=None, help="frames per sequence (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="world seed; each sequence id gets its own sub-seed")
    p.add_argument(
        "--dynamic",
        choices=("style", "on", "off"),
        default="style",
        help="moving vehicles: the sequence style's default, always (on), or never (off)",
    )
    p.add_argument(
        "--style",
        choices=("urban", "suburban", "boulevard"),
        default=None,
        help="world character of every sequence (default: the tunnel preset's own; otherwise by id, "
        "00 urban, 01 suburban, 02 boulevard, ...)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
