"""Evaluation outputs of a run: KITTI pose files, metrics.json / metrics.csv / table.md, plots,
and the zero-motion and mean-velocity reference trajectories.

Everything here works on camera-0 trajectories (N, 4, 4), the frame of KITTI's pose files and
the one the devkit scores in. The model predicts LiDAR-frame relative poses;
:func:`lidar_relative_to_cam_trajectory` turns them into a camera-0 trajectory
(``C_t = Tr @ P_t @ inv(Tr)`` with ``P_t`` the chained LiDAR poses).

Typical use (``evaluate`` / ``demo``)::

    results = {seq: (gt_cam0, lidar_relative_to_cam_trajectory(rel_pred, Tr, start=gt_cam0[0]))}
    baselines = reference_baselines({seq: gt for seq, (gt, _) in results.items()})
    write_run_outputs(out_dir, results, baselines=baselines, method="DVLO4D")
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo4d.data.kitti import write_poses
from dvlo4d.errors import ConfigError
from dvlo4d.evaluation.viz import save_errors_per_length_plot, save_sequence_bars_plot, save_trajectory_plot
from dvlo4d.geometry import accumulate_poses, lidar_to_cam, relative_poses
from dvlo4d.metrics import (
    ArrayLike,
    AteResult,
    OdometryErrors,
    RpeResult,
    as_poses,
    ate,
    kitti_odometry_errors,
    kitti_odometry_errors_pooled,
    mean_of_sequences,
    rpe,
)

__all__ = [
    "UNITS",
    "SequenceMetrics",
    "MethodMetrics",
    "evaluate_method",
    "lidar_relative_to_cam_trajectory",
    "write_lidar_relative_poses",
    "zero_motion_trajectory",
    "mean_relative_translation",
    "mean_velocity_trajectory",
    "reference_baselines",
    "format_table",
    "write_metrics_json",
    "write_metrics_csv",
    "write_run_outputs",
]

UNITS = {
    "t_rel": "percent (mean translation error of 100..800 m segments / segment length)",
    "r_rel": "deg per 100 m (the devkit's rad/m x 18000/pi)",
    "ate": "m (position RMSE after Umeyama alignment)",
    "rpe_trans": "m per frame pair",
    "rpe_rot": "deg per frame pair",
}
PROTOCOLS = ("kitti", "argoverse")
ZERO_MOTION = "Zero motion"
MEAN_VELOCITY = "Mean velocity"

# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class SequenceMetrics:
    """All figures of one estimated sequence."""

    sequence: str
    num_frames: int
    kitti: OdometryErrors
    ate_se3: AteResult
    ate_sim3: AteResult
    rpe: RpeResult

    def as_dict(self) -> dict:
        return {
            "num_frames": self.num_frames,
            **self.kitti.as_dict(),
            "ate_se3": self.ate_se3.as_dict(),
            "ate_sim3": self.ate_sim3.as_dict(),
            "rpe": self.rpe.as_dict(),
        }


@dataclass(frozen=True)
class MethodMetrics:
    """One method over a set of sequences: per sequence, the plain mean over sequences (the
    paper's Table I "mean" column) and the pooled KITTI figure (the leaderboard number)."""

    name: str
    sequences: dict[str, SequenceMetrics]
    mean_t_rel: float
    mean_r_rel: float
    pooled: OdometryErrors

    @property
    def mean_ate(self) -> float:
        """Plain mean over sequences of the SE(3)-aligned ATE RMSE [m] (Table II's "ATE")."""
        return float(np.mean([m.ate_se3.rmse for m in self.sequences.values()]))

    @property
    def mean_rpe(self) -> float:
        """Plain mean over sequences of the frame-to-frame translational RPE RMSE [m] (Table II's "RPE")."""
        return float(np.nanmean([m.rpe.trans_rmse for m in self.sequences.values()]))

    def as_dict(self) -> dict:
        return {
            "sequences": {s: m.as_dict() for s, m in self.sequences.items()},
            "mean_of_sequences": {
                "t_rel": self.mean_t_rel,
                "r_rel": self.mean_r_rel,
                "ate_se3": self.mean_ate,
                "rpe_trans": self.mean_rpe,
            },
            "pooled": {
                "t_rel": self.pooled.t_rel,
                "r_rel": self.pooled.r_rel,
                "num_segments": self.pooled.num_segments,
            },
        }


def evaluate_method(name: str, results: Mapping[str, tuple[ArrayLike, ArrayLike]]) -> MethodMetrics:
    """Score ``{seq: (gt (N, 4, 4), est (N, 4, 4))}`` camera-0 trajectories (sequences sorted)."""
    per_seq: dict[str, SequenceMetrics] = {}
    pairs = {s: (as_poses(g, f"{s} gt"), as_poses(e, f"{name} {s}")) for s, (g, e) in sorted(results.items())}
    for seq, (g, e) in pairs.items():
        per_seq[seq] = SequenceMetrics(
            sequence=seq,
            num_frames=int(g.shape[0]),
            kitti=kitti_odometry_errors(g, e),
            ate_se3=ate(g, e, "se3"),
            ate_sim3=ate(g, e, "sim3"),
            rpe=rpe(g, e, 1),
        )
    t_mean, r_mean = mean_of_sequences({s: m.kitti for s, m in per_seq.items()})
    return MethodMetrics(name, per_seq, t_mean, r_mean, kitti_odometry_errors_pooled(pairs))


# ----------------------------------------------------------------------------- trajectories


def lidar_relative_to_cam_trajectory(rel_lidar: ArrayLike, Tr: ArrayLike, start: ArrayLike | None = None) -> np.ndarray:
    """Camera-0 trajectory (N+1, 4, 4) from N LiDAR-frame relative poses ``inv(P_{t-1}) P_t``.

    ``C_t = Tr @ P_t @ inv(Tr)`` with ``P_t`` the chained relative poses; ``start`` (4, 4) is
    the camera-0 pose of frame 0 (identity, as in KITTI's files, by default). ``Tr``: the
    velodyne->cam0 matrix, (3, 4) or (4, 4).
    """
    rel = as_poses(rel_lidar, "rel_lidar")
    cam = lidar_to_cam(accumulate_poses(rel), np.asarray(Tr, dtype=np.float64))  # (N+1, 4, 4), cam[0] = I
    if start is not None:
        cam = as_poses(np.asarray(start, dtype=np.float64)[None], "start")[0] @ cam
    return cam


def write_lidar_relative_poses(
    path: str | os.PathLike, rel_lidar: ArrayLike, Tr: ArrayLike, start: ArrayLike | None = None
) -> np.ndarray:
    """Write :func:`lidar_relative_to_cam_trajectory` as a KITTI poses file; returns it."""
    cam = lidar_relative_to_cam_trajectory(rel_lidar, Tr, start)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_poses(path, cam)
    return cam


def zero_motion_trajectory(num_frames: int, start: ArrayLike | None = None) -> np.ndarray:
    """The zero-motion baseline (num_frames, 4, 4): every relative pose is the identity, so
    every pose equals ``start`` (identity by default)."""
    P0 = np.eye(4) if start is None else as_poses(np.asarray(start, dtype=np.float64)[None], "start")[0]
    return np.repeat(P0[None], num_frames, axis=0)


def mean_relative_translation(gt: ArrayLike) -> np.ndarray:
    """Mean (3,) of the translations of the relative poses ``inv(gt_{t-1}) gt_t`` (N-1 of
    them), i.e. the average per-frame motion expressed in the previous frame."""
    g = as_poses(gt, "gt")
    if g.shape[0] < 2:
        raise ValueError("mean_relative_translation: needs at least two poses")
    return relative_poses(g)[:, :3, 3].mean(axis=0)


def mean_velocity_trajectory(
    num_frames: int, mean_translation: ArrayLike, start: ArrayLike | None = None
) -> np.ndarray:
    """The mean-velocity baseline (num_frames, 4, 4): every relative pose is
    ``[I | mean_translation]`` (no rotation), i.e. a constant-velocity straight line from
    ``start`` (identity by default) along ``R_start @ mean_translation``."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(mean_translation, dtype=np.float64).reshape(3)
    rel = np.repeat(T[None], max(num_frames - 1, 0), axis=0)
    P0 = zero_motion_trajectory(1, start)[0]
    return P0 @ accumulate_poses(rel)[:num_frames]


def reference_baselines(
    gts: Mapping[str, ArrayLike], mean_translation: ArrayLike | None = None
) -> dict[str, dict[str, np.ndarray]]:
    """``{"Zero motion": {seq: traj}, "Mean velocity": {seq: traj}}`` for camera-0 GT ``{seq: (N, 4, 4)}``.

    Both start at the ground truth's first pose. The mean-velocity step is ``mean_translation``
    (3,) when given (e.g. the mean relative translation of the training sequences, a fair
    baseline); otherwise each sequence's own GT mean (an oracle that knows the average speed).
    """
    zero: dict[str, np.ndarray] = {}
    const: dict[str, np.ndarray] = {}
    for seq, gt in sorted(gts.items()):
        g = as_poses(gt, f"{seq} gt")
        step = mean_relative_translation(g) if mean_translation is None else mean_translation
        zero[seq] = zero_motion_trajectory(g.shape[0], g[0])
        const[seq] = mean_velocity_trajectory(g.shape[0], step, g[0])
    return {ZERO_MOTION: zero, MEAN_VELOCITY: const}


# ----------------------------------------------------------------------------- tables and files


def _fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _sequence_ids(methods: Sequence[MethodMetrics]) -> list[str]:
    seqs: list[str] = []
    for m in methods:
        seqs.extend(s for s in m.sequences if s not in seqs)
    return seqs


def _paired_table(
    title: str,
    methods: Sequence[MethodMetrics],
    names: tuple[str, str],
    mean_head: list[str],
    per_sequence: Callable[[SequenceMetrics], list[str]],
    mean: Callable[[MethodMetrics], list[str]],
) -> list[str]:
    """Markdown lines: one row per method, two cells per sequence, then the two mean cells."""
    seqs = _sequence_ids(methods)
    head = ["Method"] + [f"{s} {k}" for s in seqs for k in names] + mean_head
    lines = [title, "", "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for m in methods:
        cells = [m.name]
        for s in seqs:
            cells += per_sequence(m.sequences[s]) if s in m.sequences else ["", ""]
        lines.append("| " + " | ".join(cells + mean(m)) + " |")
    return lines


def format_argoverse_table(methods: Sequence[MethodMetrics]) -> str:
    """Markdown laid out like the paper's Table II: ATE / RPE per log and their plain mean
    ("Mean on 00-23" over the 24 evaluation logs; here over the logs evaluated)."""
    seqs = _sequence_ids(methods)
    span = f"{seqs[0]}-{seqs[-1]}" if len(seqs) > 1 else seqs[0]
    lines = _paired_table(
        "## Argoverse odometry: ATE [m] / RPE [m]",
        methods,
        ("ATE", "RPE"),
        [f"Mean on {span} ATE", "RPE"],
        lambda sm: [_fmt(sm.ate_se3.rmse, 3), _fmt(sm.rpe.trans_rmse, 3)],
        lambda m: [_fmt(m.mean_ate, 3), _fmt(m.mean_rpe, 3)],
    )
    lines += [
        "",
        "ATE: RMSE of the positions after an SE(3) Umeyama alignment of the whole log; RPE: RMSE "
        "of the translation error of consecutive sweeps (10 Hz). Mean: plain mean over the logs.",
        "",
    ]
    return "\n".join(lines)


def format_table(methods: Sequence[MethodMetrics], protocol: str = "kitti") -> str:
    """Markdown laid out like the paper's Table I (per-sequence t_rel / r_rel and their plain
    mean), then the pooled leaderboard figure and an ATE / RPE table. ``protocol="argoverse"``
    puts the Table II layout (:func:`format_argoverse_table`) first."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    lines = _paired_table(
        "## KITTI odometry: t_rel [%] / r_rel [deg/100 m]",
        methods,
        ("t_rel", "r_rel"),
        ["Mean t_rel", "Mean r_rel"],
        lambda sm: [_fmt(sm.kitti.t_rel), _fmt(sm.kitti.r_rel)],
        lambda m: [_fmt(m.mean_t_rel), _fmt(m.mean_r_rel)],
    )
    lines += [
        "",
        'Mean: plain mean of the per-sequence values (the paper\'s "mean" column). '
        "Pooled over all segments of all sequences (the KITTI leaderboard figure):",
        "",
    ]
    for m in methods:
        lines.append(
            f"- {m.name}: t_rel {_fmt(m.pooled.t_rel)} %, r_rel {_fmt(m.pooled.r_rel)} deg/100 m ({m.pooled.num_segments} segments)"
        )
    lines += [
        "",
        "## ATE / RPE",
        "",
        "| Method | Sequence | Frames | Segments | ATE SE(3) [m] | ATE Sim(3) [m] | RPE trans [m] | RPE rot [deg] |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for m in methods:
        for s, sm in m.sequences.items():
            lines.append(
                f"| {m.name} | {s} | {sm.num_frames} | {sm.kitti.num_segments} | {_fmt(sm.ate_se3.rmse, 3)} | "
                f"{_fmt(sm.ate_sim3.rmse, 3)} | {_fmt(sm.rpe.trans_rmse, 4)} | {_fmt(sm.rpe.rot_rmse, 4)} |"
            )
    lines += ["", "ATE: position RMSE after Umeyama alignment; RPE: RMSE over consecutive frame pairs.", ""]
    kitti_part = "\n".join(lines)
    return format_argoverse_table(methods) + "\n" + kitti_part if protocol == "argoverse" else kitti_part


def _json_ready(obj: object) -> object:
    """NaN/inf to None (strict JSON), numpy scalars to Python."""
    if isinstance(obj, dict):
        return {str(k): _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write_metrics_json(path: str | os.PathLike, main: MethodMetrics, baselines: Sequence[MethodMetrics] = ()) -> Path:
    """``{"method", "units", "sequences", "mean_of_sequences", "pooled", "baselines": {name: ...}}``;
    NaN is written as null."""
    doc = {"method": main.name, "units": UNITS, **main.as_dict(), "baselines": {b.name: b.as_dict() for b in baselines}}
    path = Path(path)
    path.write_text(json.dumps(_json_ready(doc), indent=2, allow_nan=False) + "\n")
    return path


CSV_COLUMNS = (
    "method",
    "sequence",
    "num_frames",
    "num_segments",
    "t_rel",
    "r_rel",
    "ate_se3_rmse",
    "ate_sim3_rmse",
    "rpe_trans_rmse",
    "rpe_rot_rmse",
)


def write_metrics_csv(path: str | os.PathLike, methods: Sequence[MethodMetrics]) -> Path:
    """One row per (method, sequence), then ``mean_of_sequences`` and ``pooled`` rows per
    method (columns :data:`CSV_COLUMNS`; empty where not defined, NaN as empty)."""

    def cell(x: object) -> object:
        return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else x

    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for m in methods:
            for s, sm in m.sequences.items():
                w.writerow(
                    [
                        cell(v)
                        for v in (
                            m.name,
                            s,
                            sm.num_frames,
                            sm.kitti.num_segments,
                            sm.kitti.t_rel,
                            sm.kitti.r_rel,
                            sm.ate_se3.rmse,
                            sm.ate_sim3.rmse,
                            sm.rpe.trans_rmse,
                            sm.rpe.rot_rmse,
                        )
                    ]
                )
            w.writerow(
                [cell(v) for v in (m.name, "mean_of_sequences", "", "", m.mean_t_rel, m.mean_r_rel, "", "", "", "")]
            )
            w.writerow(
                [
                    cell(v)
                    for v in (
                        m.name,
                        "pooled",
                        "",
                        m.pooled.num_segments,
                        m.pooled.t_rel,
                        m.pooled.r_rel,
                        "",
                        "",
                        "",
                        "",
                    )
                ]
            )
    return path


_OUTPUT_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def check_output_name(sequence: str) -> None:
    """A sequence id names output files (``poses/<seq>.txt``, ``plots/trajectory_<seq>.png``): it
    must be letters, digits, '_' or '-', so that no file lands outside the output folder."""
    if not _OUTPUT_NAME.match(str(sequence)):
        raise ConfigError(f"sequence id {sequence!r} cannot name an output file (letters, digits, '_' or '-' only)")


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "baseline"


def write_run_outputs(
    out_dir: str | os.PathLike,
    results: Mapping[str, tuple[ArrayLike, ArrayLike]],
    baselines: Mapping[str, Mapping[str, ArrayLike]] | None = None,
    method: str = "DVLO4D",
    write_pose_files: bool = True,
    plots: bool = True,
    protocol: str = "kitti",
) -> list[MethodMetrics]:
    """Score and write a run. ``results``: ``{seq: (gt_cam0 (N, 4, 4), est_cam0 (N, 4, 4))}``;
    ``baselines``: ``{name: {seq: est_cam0}}`` scored against the same GT (see
    :func:`reference_baselines`).

    Writes under ``out_dir``: ``poses/<seq>.txt`` (the estimate, KITTI format) and
    ``baselines/<name>/<seq>.txt`` when ``write_pose_files``; ``metrics.json``, ``metrics.csv``,
    ``table.md``; with ``plots``: ``plots/trajectory_<seq>.png``, ``plots/errors_per_length.png``
    and ``plots/sequences.png``. ``protocol`` "argoverse" leads ``table.md`` with the ATE / RPE
    table of the paper's Table II. Returns the scores, the method first then the baselines.
    """
    for s in results:
        check_output_name(s)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gts = {s: g for s, (g, _) in results.items()}
    main = evaluate_method(method, results)
    others = []
    for name, ests in (baselines or {}).items():
        missing = set(gts) - set(ests)
        if missing:
            raise ValueError(f"baseline {name!r} lacks sequences {sorted(missing)}")
        others.append(evaluate_method(name, {s: (gts[s], ests[s]) for s in gts}))
    if write_pose_files:
        (out / "poses").mkdir(exist_ok=True)
        for s, (_, e) in results.items():
            write_poses(out / "poses" / f"{s}.txt", as_poses(e))
        for name, ests in (baselines or {}).items():
            folder = out / "baselines" / _slug(name)
            folder.mkdir(parents=True, exist_ok=True)
            for s in gts:
                write_poses(folder / f"{s}.txt", as_poses(ests[s]))
    write_metrics_json(out / "metrics.json", main, others)
    write_metrics_csv(out / "metrics.csv", [main, *others])
    (out / "table.md").write_text(format_table([main, *others], protocol))
    if plots:
        write_plots(out / "plots", results, baselines or {}, [main, *others])
    return [main, *others]


def write_plots(
    folder: Path,
    results: Mapping[str, tuple[ArrayLike, ArrayLike]],
    baselines: Mapping[str, Mapping[str, ArrayLike]],
    scores: Sequence[MethodMetrics],
) -> None:
    """``trajectory_<seq>.png`` (ground truth and every method of the table), ``sequences.png``
    (t_rel / r_rel bars of every method per sequence and their mean) and
    ``errors_per_length.png`` (the first method per sequence and pooled; it names the segment
    lengths that had no segment, e.g. 300-800 m on sequences shorter than 300 m)."""
    main = scores[0]
    for s, (g, e) in sorted(results.items()):
        estimates = {main.name: e, **{name: ests[s] for name, ests in baselines.items()}}
        save_trajectory_plot(folder / f"trajectory_{s}.png", g, estimates, title=f"Sequence {s}")
    per_length = {s: sm.kitti for s, sm in main.sequences.items()}
    per_length["pooled"] = main.pooled
    save_errors_per_length_plot(folder / "errors_per_length.png", per_length, title=main.name)
    bars = {
        m.name: {
            **{s: (sm.kitti.t_rel, sm.kitti.r_rel) for s, sm in m.sequences.items()},
            "mean": (m.mean_t_rel, m.mean_r_rel),
        }
        for m in scores
    }
    save_sequence_bars_plot(folder / "sequences.png", bars, title="KITTI t_rel / r_rel per sequence")
