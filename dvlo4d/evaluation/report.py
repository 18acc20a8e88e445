"""Scoring a run and writing its evaluation outputs: KITTI pose files, metrics.json /
metrics.csv / table.md and plots.

Everything here works on camera-0 trajectories (N, 4, 4), the frame of KITTI's pose files and
the one the devkit scores in; :mod:`dvlo4d.evaluation.trajectories` builds them (the model's
estimate from its LiDAR-frame relative poses, and the zero-motion and mean-velocity references).

Typical use (``evaluate`` / ``demo``)::

    results = {seq: (gt_cam0, lidar_relative_to_cam_trajectory(rel_pred, Tr, start=gt_cam0[0]))}
    baselines = reference_baselines({seq: gt for seq, (gt, _) in results.items()})
    write_run_outputs(out_dir, results, baselines=baselines, method="DVLO4D")
"""

from __future__ import annotations

import csv
import io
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
from dvlo4d.runtime.files import atomic_write, json_ready, write_text

__all__ = [
    "UNITS",
    "SequenceMetrics",
    "MethodMetrics",
    "evaluate_method",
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


def write_metrics_json(path: str | os.PathLike, main: MethodMetrics, baselines: Sequence[MethodMetrics] = ()) -> Path:
    """``{"method", "units", "sequences", "mean_of_sequences", "pooled", "baselines": {name: ...}}``;
    NaN is written as null."""
    doc = {"method": main.name, "units": UNITS, **main.as_dict(), "baselines": {b.name: b.as_dict() for b in baselines}}
    path = Path(path)
    write_text(path, json.dumps(json_ready(doc), indent=2, allow_nan=False) + "\n")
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

    rows: list[tuple] = [CSV_COLUMNS]
    for m in methods:
        for s, sm in m.sequences.items():
            k = sm.kitti
            rows.append(
                (m.name, s, sm.num_frames, k.num_segments, k.t_rel, k.r_rel)
                + (sm.ate_se3.rmse, sm.ate_sim3.rmse, sm.rpe.trans_rmse, sm.rpe.rot_rmse)
            )
        rows.append((m.name, "mean_of_sequences", "", "", m.mean_t_rel, m.mean_r_rel, "", "", "", ""))
        rows.append((m.name, "pooled", "", m.pooled.num_segments, m.pooled.t_rel, m.pooled.r_rel, "", "", "", ""))
    text = io.StringIO(newline="")
    csv.writer(text).writerows([cell(v) for v in row] for row in rows)
    path = Path(path)
    with atomic_write(path, "wb") as f:  # bytes: csv's own \r\n line ends, untranslated
        f.write(text.getvalue().encode())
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
    write_text(out / "table.md", format_table([main, *others], protocol))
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
