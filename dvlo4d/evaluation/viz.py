"""Evaluation plots: trajectory top views, errors per segment length, per-sequence bars.

Figures are built on :class:`matplotlib.figure.Figure` with the Agg canvas directly (no pyplot,
no global backend state, safe in worker threads). ``plot_*`` return the Figure; ``save_figure``
writes a PNG of exactly ``figsize * dpi`` pixels. Trajectories are camera-0 poses (N, 4, 4):
x right, y down, z forward, so the top view is z (forward) against x (right), as the KITTI
devkit draws them. Every trajectory picture of the project uses this frame (the evaluation PNGs,
the TensorBoard ``val/trajectory/<seq>`` images of ``fit`` and the demo);
:func:`camera_trajectory` converts LiDAR-frame poses first, and the axes say which frame.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from dvlo4d.metrics import ArrayLike, OdometryErrors, as_poses

__all__ = [
    "new_figure",
    "save_figure",
    "plot_trajectory",
    "camera_trajectory",
    "plot_errors_per_length",
    "missing_lengths_note",
    "plot_sequence_bars",
    "save_trajectory_plot",
    "save_errors_per_length_plot",
    "save_sequence_bars_plot",
]

DEFAULT_DPI = 100
# KITTI's velodyne -> camera-0 axes without the lever arm: camera x = -LiDAR y, y = -LiDAR z, z = LiDAR x
KITTI_AXES = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def camera_trajectory(lidar_poses: ArrayLike, Tr: ArrayLike | None = None) -> np.ndarray:
    """LiDAR-frame poses (N, 4, 4) as camera-0 poses ``Tr @ P @ inv(Tr)`` for the top view;
    ``Tr`` (3, 4) or (4, 4) velodyne -> camera 0, or None for the KITTI axes (:data:`KITTI_AXES`)."""
    P = as_poses(lidar_poses, "lidar_poses")
    T = np.eye(4)
    src = KITTI_AXES if Tr is None else np.asarray(Tr, dtype=np.float64)
    T[: src.shape[0], :4] = src[:, :4]
    return T @ P @ np.linalg.inv(T)


def new_figure(figsize: tuple[float, float]) -> Figure:
    """A Figure attached to an Agg canvas."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = DEFAULT_DPI) -> Path:
    """Write ``fig`` as PNG (parents created); size ``figsize * dpi`` pixels. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=dpi)
    return path


def plot_trajectory(
    gt: ArrayLike,
    estimates: ArrayLike | Mapping[str, ArrayLike],
    title: str = "",
    figsize: tuple[float, float] = (6.0, 6.0),
) -> Figure:
    """Top view (x, z) of camera-0 poses: the ground truth (black) and each estimate ``{label:
    (N, 4, 4)}`` (or one (N, 4, 4) estimate, labelled "estimate"); equal axes, start marked, the
    axes labelled with the frame (LiDAR-frame poses: :func:`camera_trajectory` first)."""
    if not isinstance(estimates, Mapping):
        estimates = {"estimate": estimates}
    fig = new_figure(figsize)
    ax = fig.add_subplot(1, 1, 1)
    g = as_poses(gt, "gt")
    ax.plot(g[:, 0, 3], g[:, 2, 3], color="black", linewidth=1.5, label="ground truth")
    for label, est in estimates.items():
        e = as_poses(est, label)
        ax.plot(e[:, 0, 3], e[:, 2, 3], linewidth=1.2, label=label)
    ax.plot([g[0, 0, 3]], [g[0, 2, 3]], "o", color="black", markersize=5, label="start")
    ax.set_xlabel("x [m] (camera 0: right)")
    ax.set_ylabel("z [m] (camera 0: forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def plot_errors_per_length(
    results: Mapping[str, OdometryErrors], title: str = "", figsize: tuple[float, float] = (10.0, 4.0)
) -> Figure:
    """t_rel (%) and r_rel (deg/100 m) against segment length, one line per ``{label: result}``
    (e.g. one per sequence or method); lengths without segments are left out, and the figure
    says which (:func:`missing_lengths_note`)."""
    fig = new_figure(figsize)
    ax_t, ax_r = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    note = missing_lengths_note(results)
    if note:
        fig.text(0.5, 0.01, note, ha="center", va="bottom", fontsize="small", color="firebrick")
    for label, res in results.items():
        rows = [le for le in res.per_length.values() if le.num_segments]
        lengths = [le.length for le in rows]
        ax_t.plot(lengths, [le.t_rel for le in rows], "o-", label=label)
        ax_r.plot(lengths, [le.r_rel for le in rows], "o-", label=label)
    ax_t.set_ylabel("translation error [%]")
    ax_r.set_ylabel("rotation error [deg/100 m]")
    for ax in (ax_t, ax_r):
        ax.set_xlabel("segment length [m]")
        ax.grid(True, linewidth=0.3)
        ax.legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06 if note else 0, 1, 1))
    return fig


def _metres(lengths: list[float]) -> str:
    return ", ".join(f"{x:g}" for x in lengths) + " m"


def missing_lengths_note(results: Mapping[str, OdometryErrors]) -> str:
    """ "" when every segment length has segments in some result, else a line naming the
    lengths shown and those without any segment (trajectories shorter than them)."""
    lengths = sorted({le.length for res in results.values() for le in res.per_length.values()})
    shown = [
        x for x in lengths if any(res.per_length[x].num_segments for res in results.values() if x in res.per_length)
    ]
    absent = [x for x in lengths if x not in shown]
    if not absent:
        return ""
    if not shown:
        return f"no segment of any length ({_metres(absent)}): the trajectories are too short to score"
    return f"only {_metres(shown)} segments exist here; none of {_metres(absent)} (the trajectories are shorter)"


def plot_sequence_bars(
    table: Mapping[str, Mapping[str, tuple[float, float]]], title: str = "", figsize: tuple[float, float] = (10.0, 4.0)
) -> Figure:
    """Grouped bars of t_rel (%) and r_rel (deg/100 m) per sequence.

    ``table``: ``{method: {sequence or "mean": (t_rel, r_rel)}}``; the x axis is the union of the
    sequence labels in first-seen order; a missing or NaN value draws no bar.
    """
    fig = new_figure(figsize)
    ax_t, ax_r = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    labels: list[str] = []
    for rows in table.values():
        labels.extend(k for k in rows if k not in labels)
    x = np.arange(len(labels))
    width = 0.8 / max(len(table), 1)
    for m, (method, rows) in enumerate(table.items()):
        t = [rows.get(k, (np.nan, np.nan))[0] for k in labels]
        r = [rows.get(k, (np.nan, np.nan))[1] for k in labels]
        offset = (m - (len(table) - 1) / 2) * width
        ax_t.bar(x + offset, t, width, label=method)
        ax_r.bar(x + offset, r, width, label=method)
    ax_t.set_ylabel("t_rel [%]")
    ax_r.set_ylabel("r_rel [deg/100 m]")
    for ax in (ax_t, ax_r):
        ax.set_xticks(x, labels)
        ax.set_xlabel("sequence")
        ax.grid(True, axis="y", linewidth=0.3)
        ax.legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_trajectory_plot(
    path: str | os.PathLike,
    gt: ArrayLike,
    estimates: ArrayLike | Mapping[str, ArrayLike],
    title: str = "",
    dpi: int = DEFAULT_DPI,
) -> Path:
    """:func:`plot_trajectory` written as PNG."""
    return save_figure(plot_trajectory(gt, estimates, title), path, dpi)


def save_errors_per_length_plot(
    path: str | os.PathLike, results: Mapping[str, OdometryErrors], title: str = "", dpi: int = DEFAULT_DPI
) -> Path:
    """:func:`plot_errors_per_length` written as PNG."""
    return save_figure(plot_errors_per_length(results, title), path, dpi)


def save_sequence_bars_plot(
    path: str | os.PathLike,
    table: Mapping[str, Mapping[str, tuple[float, float]]],
    title: str = "",
    dpi: int = DEFAULT_DPI,
) -> Path:
    """:func:`plot_sequence_bars` written as PNG."""
    return save_figure(plot_sequence_bars(table, title), path, dpi)
