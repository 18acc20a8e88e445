"""The held-out table of docs/PAPER_SCALE.md from the ``metrics.json`` of ``dvlo4d evaluate``.

One row per trained seed, their mean and standard deviation, and the reference rows (zero motion,
mean velocity, KISS-ICP: the same for every checkpoint, taken from the first evaluation that has
them). Per sequence: t_rel [%], r_rel [deg/100 m] (KITTI devkit, 100-800 m segments) and the RPE
per frame pair (``rpe_trans_rmse`` [m], ``rpe_rot_rmse`` [deg, float64 atan2]). Writes the JSON
(numbers, not strings) and prints the markdown table::

    python scripts/heldout_table.py --name kitti_solver --out docs/paper_scale/heldout/heldout_table.json \\
        --eval 0:eval_heldout_s0 --eval 1:eval_heldout_s1 --steps 0:880 --steps 1:900 \\
        --fit 0:runs/kitti_solver_s0/csv/version_0/metrics.csv --fit 1:... --curves training_curves.png
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

KEYS = ("t_rel", "r_rel", "rpe_trans_rmse", "rpe_rot_rmse")


def sequence_row(seq: dict) -> dict:
    """t_rel, r_rel and the per-pair RPE of one sequence of a metrics.json."""
    return {
        "t_rel": seq["t_rel"],
        "r_rel": seq["r_rel"],
        "rpe_trans_rmse": seq["rpe"]["trans_rmse"],
        "rpe_rot_rmse": seq["rpe"]["rot_rmse"],
        "num_frames": seq["num_frames"],
        "num_segments": seq["num_segments"],
    }


def method_row(metrics: dict, sequences: list[str]) -> dict:
    """Per-sequence rows and their plain mean (the paper's "mean" column)."""
    rows = {s: sequence_row(metrics["sequences"][s]) for s in sequences}
    mean = {k: statistics.fmean(rows[s][k] for s in sequences) for k in KEYS}
    return {"sequences": rows, "mean_of_sequences": mean}


def spread(rows: list[dict], sequences: list[str]) -> dict:
    """Mean and sample SD over seeds of every per-sequence figure and of the means."""

    def ms(values: list[float]) -> dict:
        return {"mean": statistics.fmean(values), "sd": statistics.stdev(values) if len(values) > 1 else 0.0}

    out = {s: {k: ms([r["sequences"][s][k] for r in rows]) for k in KEYS} for s in sequences}
    out["mean_of_sequences"] = {k: ms([r["mean_of_sequences"][k] for r in rows]) for k in KEYS}
    return out


def markdown(table: dict, sequences: list[str]) -> str:
    head = " | ".join(f"{s} t_rel | {s} r_rel" for s in sequences)
    lines = [
        f"| method | {head} | mean t_rel | mean r_rel | RPE t [m] {' / '.join(sequences)} | RPE r [deg] {' / '.join(sequences)} |",
        "|---" + "|---:" * (2 * len(sequences) + 4) + "|",
    ]

    def line(name: str, row: dict) -> str:
        seq = " | ".join(f"{row['sequences'][s]['t_rel']:.2f} | {row['sequences'][s]['r_rel']:.2f}" for s in sequences)
        m = row["mean_of_sequences"]
        rt = " / ".join(f"{row['sequences'][s]['rpe_trans_rmse']:.3f}" for s in sequences)
        rr = " / ".join(f"{row['sequences'][s]['rpe_rot_rmse']:.3f}" for s in sequences)
        return f"| {name} | {seq} | {m['t_rel']:.2f} | {m['r_rel']:.2f} | {rt} | {rr} |"

    for row in table["seeds"]:
        lines.append(line(f"`{table['name']}` seed {row['seed']} ({row['steps']} steps)", row))
    sp = table["seed_spread"]
    cells = " | ".join(
        f"{sp[s]['t_rel']['mean']:.2f} ± {sp[s]['t_rel']['sd']:.2f} | {sp[s]['r_rel']['mean']:.2f} ± {sp[s]['r_rel']['sd']:.2f}"
        for s in sequences
    )
    m = sp["mean_of_sequences"]
    lines.append(
        f"| `{table['name']}`, mean ± SD of {len(table['seeds'])} seeds | {cells} | **{m['t_rel']['mean']:.2f} ± "
        f"{m['t_rel']['sd']:.2f}** | {m['r_rel']['mean']:.2f} ± {m['r_rel']['sd']:.2f} | | "
        f"{m['rpe_rot_rmse']['mean']:.3f} ± {m['rpe_rot_rmse']['sd']:.3f} (mean) |"
    )
    for name, row in table["references"].items():
        lines.append(line(name, row))
    return "\n".join(lines)


def plot_fits(fits: list[tuple[str, Path]], out: Path) -> None:
    """Training loss and validation RPE (rotation, translation) per optimizer step of each fit's
    ``metrics.csv`` (Lightning's CSV logger), one line per seed, into ``out`` (PNG)."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for seed, path in fits:
        with open(path) as f:
            rows = list(csv.DictReader(f))

        def series(key: str) -> tuple[list[float], list[float]]:
            pts = [(float(r["step"]), float(r[key])) for r in rows if r.get(key)]
            return [p[0] for p in pts], [p[1] for p in pts]

        axes[0].plot(*series("train/loss_step"), lw=0.6, label=f"seed {seed}")
        axes[1].plot(*series("val/rpe_r_mean"), "o-", label=f"seed {seed}")
        axes[2].plot(*series("val/rpe_t_mean"), "o-", label=f"seed {seed}")
    for ax, title in zip(
        axes,
        ("training loss (CAL, Eq. 8-9)", "validation RPE, rotation [deg/pair]", "validation RPE, translation [m/pair]"),
    ):
        ax.set_title(title)
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--name", required=True, help="the config's name, for the rows")
    ap.add_argument("--eval", action="append", required=True, help="SEED:DIR of a dvlo4d evaluate --out")
    ap.add_argument("--steps", action="append", default=[], help="SEED:N optimizer steps of that seed's fit")
    ap.add_argument("--out", type=Path, required=True, help="the JSON to write")
    ap.add_argument("--fit", action="append", default=[], help="SEED:metrics.csv of that seed's fit (for --curves)")
    ap.add_argument("--curves", type=Path, default=None, help="a PNG of the fits' training loss and validation RPE")
    args = ap.parse_args()
    if args.curves is not None:
        plot_fits([(seed, Path(p)) for seed, p in (f.split(":", 1) for f in args.fit)], args.curves)
    steps = dict(s.split(":", 1) for s in args.steps)
    runs = [
        (seed, json.loads((Path(d) / "metrics.json").read_text())) for seed, d in (e.split(":", 1) for e in args.eval)
    ]
    sequences = sorted(runs[0][1]["sequences"])
    seeds = [
        {"seed": int(seed), "steps": int(steps[seed]) if seed in steps else None, **method_row(m, sequences)}
        for seed, m in runs
    ]
    refs = next((m["baselines"] for _, m in runs if m.get("baselines")), {})
    table = {
        "name": args.name,
        "units": runs[0][1]["units"],
        "seeds": seeds,
        "seed_spread": spread(seeds, sequences),
        "references": {name: method_row(b, sequences) for name, b in refs.items()},
    }
    args.out.write_text(json.dumps(table, indent=1) + "\n")
    print(markdown(table, sequences))


if __name__ == "__main__":
    main()
