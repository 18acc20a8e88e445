"""The figure of registration curves (``registration.png``, ``compare.png``): correlation and
nRMSE of forward motion and yaw against optimizer steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot(curves: dict[str, list[dict]], path: Path, styles: dict[str, tuple[str, str]] | None = None) -> Path:
    """Forward and yaw correlation (top) and nRMSE (bottom, log scale) vs optimizer steps, one line
    per (training kind, scored kind); missing values (a constant prediction) are gaps. ``styles``:
    curve name -> (colour, line style). One legend under the panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
    panels = (
        ("forward_corr", "forward motion", "correlation with the truth"),
        ("yaw_corr", "yaw", "correlation with the truth"),
        ("forward_nrmse", "forward motion", "nRMSE (1 = predicting the mean)"),
        ("yaw_nrmse", "yaw", "nRMSE (1 = predicting the mean)"),
    )
    for ax, (key, title, ylabel) in zip(axes.flat, panels):
        for kind, pts in curves.items():
            scored_kinds = [k for k in pts[0] if isinstance(pts[0][k], dict)]
            for scored in scored_kinds:
                values = [np.nan if p[scored].get(key) is None else p[scored][key] for p in pts]
                colour, line = (styles or {}).get(kind, (None, "-"))
                label = (
                    f"trained on {kind}, scored on {scored} pairs" if len(scored_kinds) > 1 or scored != kind else kind
                )
                ax.plot([p["step"] for p in pts], values, marker="o", ms=3, color=colour, ls=line, label=label)
        if key.endswith("corr"):
            ax.axhline(0.0, color="grey", lw=0.8)
            ax.set_ylim(-1, 1)
        else:
            ax.axhline(1.0, color="grey", lw=0.8)
            ax.set_yscale("log")
        ax.set(ylabel=ylabel, title=title)
    for ax in axes[1]:
        ax.set_xlabel("optimizer steps")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2 if len(labels) > 3 else 1, fontsize=8)
    fig.tight_layout(rect=(0, 0.04 + 0.025 * ((len(labels) + 1) // 2), 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
