"""``dvlo4d bench synth``: frames per second of the synthetic world (LiDAR + camera per frame)."""

from __future__ import annotations

import argparse
import time

NAME = "synth"
HELP = "synthetic world: frames/s of LiDAR + camera simulation (JSON)"
EXAMPLES = (
    "dvlo4d bench synth                        # kitti preset: HDL-64E-like LiDAR + 1241 x 376 image",
    "dvlo4d bench synth --preset tiny --frames 50",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        choices=("tiny", "kitti", "ring-tiny", "ring"),
        default="kitti",
        help="sensor sizes, as dvlo4d synth --preset",
    )
    parser.add_argument("--frames", type=int, default=10, help="frames to simulate (after one warm-up frame)")
    parser.add_argument("--sequences", default="00", help="one sequence id (picks the style)")
    parser.add_argument("--seed", type=int, default=0, help="world seed")


def run(args: argparse.Namespace) -> dict:
    """Build one sequence's world, then time ``args.frames`` frames (in memory, no disk): wall
    clock and this process's CPU time (the latter is robust to other jobs on a shared machine)."""
    from dvlo4d.data.kitti import parse_sequence_list
    from dvlo4d.data.synth import SynthSequence
    from dvlo4d.errors import ConfigError

    try:
        ids = parse_sequence_list(args.sequences)
    except ValueError as exc:
        raise ConfigError(f"--sequences: {exc}") from None
    if len(ids) != 1:
        raise ConfigError(f"bench synth times one sequence, --sequences {args.sequences} names {len(ids)}")
    sequence = ids[0]
    t0 = time.perf_counter()
    seq = SynthSequence(args.preset, sequence, args.frames + 1, args.seed)
    build = time.perf_counter() - t0
    seq.frame(0)
    points = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, args.frames + 1):
        points += len(seq.frame(i).scan)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "benchmark": NAME,
        "preset": args.preset,
        "sequence": sequence,
        "style": seq.style.name,
        "frames": args.frames,
        "world_build_s": round(build, 3),
        "world_triangles": len(seq.world.mesh),
        "seconds_per_frame": round(elapsed / args.frames, 4),
        "cpu_seconds_per_frame": round(cpu / args.frames, 4),
        "frames_per_s": round(args.frames / elapsed, 2),
        "points_per_scan": round(points / args.frames),
        "cameras": len(seq.cameras),
        "image_size": [seq.camera.height, seq.camera.width],
    }
