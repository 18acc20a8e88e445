"""``dvlo4d metrics --gt DIR --est DIR``: score KITTI-format pose files like the KITTI devkit.

Reads ``<seq>.txt`` from both folders (12 floats a line, camera-0 poses, one per GT frame),
prints the table (per-sequence t_rel [%] / r_rel [deg/100 m], their mean, the pooled
leaderboard figure, ATE and RPE) and, with ``--out``, writes metrics.json, metrics.csv,
table.md, the pose files and plots there.
"""

from __future__ import annotations

import argparse

from dvlo4d.cli.help import command_parser


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dvlo4d.data.kitti import parse_sequence_list, read_poses
    from dvlo4d.errors import ConfigError, DataFormatError
    from dvlo4d.evaluation.baselines import parse_baselines
    from dvlo4d.evaluation.report import evaluate_method, format_table, write_run_outputs
    from dvlo4d.evaluation.trajectories import MEAN_VELOCITY, ZERO_MOTION, reference_baselines

    wanted = parse_baselines(args.baselines)
    if "kiss-icp" in wanted:
        raise ConfigError(
            "metrics --baselines kiss-icp: KISS-ICP needs the LiDAR scans, which pose files do not "
            "hold; run dvlo4d evaluate --baselines kiss-icp on the KITTI root or shards instead"
        )
    gt_dir, est_dir = Path(args.gt), Path(args.est)
    for d in (gt_dir, est_dir):
        if not d.is_dir():
            raise DataFormatError(d, "not a folder")
    if args.sequences:
        try:
            seqs = parse_sequence_list(args.sequences)
        except ValueError as exc:
            raise DataFormatError(args.sequences, str(exc)) from exc
    else:
        seqs = sorted(p.stem for p in est_dir.glob("*.txt") if (gt_dir / p.name).is_file())
        if not seqs:
            raise DataFormatError(est_dir, f"no <seq>.txt here with a namesake in {gt_dir}")
    results = {}
    for s in seqs:
        gt, est = read_poses(gt_dir / f"{s}.txt"), read_poses(est_dir / f"{s}.txt")
        if gt.shape[0] != est.shape[0]:
            raise DataFormatError(est_dir / f"{s}.txt", f"{est.shape[0]} poses, but the ground truth has {gt.shape[0]}")
        results[s] = (gt, est)
    baselines = None
    if wanted:
        refs = reference_baselines({s: g for s, (g, _) in results.items()})
        baselines = {
            name: refs[name]
            for name, key in ((ZERO_MOTION, "zero-motion"), (MEAN_VELOCITY, "mean-velocity"))
            if key in wanted
        }
    if args.out:
        scores = write_run_outputs(args.out, results, baselines=baselines, method=args.method)
    else:
        scores = [evaluate_method(args.method, results)]
        scores += [
            evaluate_method(n, {s: (results[s][0], e[s]) for s in results}) for n, e in (baselines or {}).items()
        ]
    print(format_table(scores))
    if args.out:
        print(f"wrote metrics.json, metrics.csv, table.md, poses/ and plots/ to {args.out}")
    return 0


def add_baselines_option(p: argparse.ArgumentParser, help_text: str, default: str = "") -> None:
    """``--baselines [LIST]`` (the same flag in evaluate and metrics): absent -> ``default`` (metrics:
    no reference rows; evaluate: zero-motion,mean-velocity), bare -> zero-motion,mean-velocity,
    ``none``, ``all`` or a comma-separated list (checked when the command runs)."""
    p.add_argument(
        "--baselines", nargs="?", const="zero-motion,mean-velocity", default=default, metavar="LIST", help=help_text
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(
        sub,
        "metrics",
        help="score KITTI-format pose files (t_rel, r_rel, ATE, RPE)",
        description=__doc__,
        examples=(
            "dvlo4d metrics --gt /data/kitti/poses --est eval/poses --sequences 07-10",
            "dvlo4d metrics --gt /data/kitti/poses --est other_method/ --sequences 09,10 --out scored --baselines",
        ),
    )
    p.add_argument("--gt", required=True, help="folder of ground-truth <seq>.txt pose files")
    p.add_argument("--est", required=True, help="folder of estimated <seq>.txt pose files")
    p.add_argument(
        "--sequences", default="", help='e.g. "09,10" or "07-10" (default: every <seq>.txt in --est with a GT file)'
    )
    p.add_argument(
        "--out",
        default="",
        help="output folder for metrics.json, metrics.csv, table.md, poses and plots (default: print the table only)",
    )
    p.add_argument("--method", default="estimate", help="row name of the estimate in the table")
    add_baselines_option(
        p,
        "add reference rows, comma-separated from zero-motion,mean-velocity (per-sequence "
        "GT mean); bare flag: both. kiss-icp needs the scans: use dvlo4d evaluate",
    )
    p.set_defaults(func=_run)
