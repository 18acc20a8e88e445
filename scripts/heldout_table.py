"""The held-out table of docs/PAPER_SCALE.md from the ``metrics.json`` of ``dvlo4d evaluate``.

One row per trained seed, their mean and standard deviation, and the reference rows (zero motion,
mean velocity, KISS-ICP: the same for every checkpoint, taken from the first evaluation that has
them). Per sequence: t_rel [%], r_rel [deg/100 m] (KITTI devkit, 100-800 m segments) and the RPE
per frame pair (``rpe_trans_rmse`` [m], ``rpe_rot_rmse`` [deg, float64 atan2]). Writes the JSON
(numbers, not strings) and prints the markdown table::

    python scripts/heldout_table.py --name kitti_solver --out docs/paper_scale/heldout/heldout_table.json \\
        --eval 0:eval_heldout_s0 --eval 1:eval_heldout_s1 --steps 0:880 --steps 1:900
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--name", required=True, help="the config's name, for the rows")
    ap.add_argument("--eval", action="append", required=True, help="SEED:DIR of a dvlo4d evaluate --out")
    ap.add_argument("--steps", action="append", default=[], help="SEED:N optimizer steps of that seed's fit")
    ap.add_argument("--out", type=Path, required=True, help="the JSON to write")
    args = ap.parse_args()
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
