"""``--compare``: several saved ``registration.json`` files in one plot (``compare.png``) and,
per group of runs that differ only in the seed, the spread of each score over the seeds
(``compare.json``). No training."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dvlo4d.benchmarks.registration.plot import plot
from dvlo4d.benchmarks.registration.results import NAME, write_result
from dvlo4d.benchmarks.registration.scores import METRICS


def compare(files: list[str], out: Path) -> dict:
    """One plot of saved runs: each curve named by its run's overrides (or its folder), seed and
    kind; runs that differ only in the seed share a colour. Also writes ``<out>/compare.json``:
    per group (the name without the seed) and step, the mean, min and max of each score over the
    seeds that reached that step, and their train time and pairs/s."""
    curves, groups = {}, {}
    runs = [json.loads(Path(f).read_text()) for f in files]
    common = set.intersection(*(set(r.get("overrides") or []) for r in runs)) if len(runs) > 1 else set()
    for f, saved in zip(files, runs):  # each run named by the overrides the others do not share
        name = " ".join(o for o in saved.get("overrides") or [] if o not in common) or Path(f).parent.name
        for kind, pts in saved["curves"].items():
            group = f"{name} ({kind})"
            label = f"{name} seed {saved['seed']} ({kind})" if "seed" in saved else group
            curves[label] = pts
            groups.setdefault(group, []).append((saved.get("seed"), pts))
    colours = {g: f"C{i}" for i, g in enumerate(groups)}
    styles = {}
    for g, runs in groups.items():
        for j, (_, pts) in enumerate(runs):
            label = next(k for k, v in curves.items() if v is pts)
            styles[label] = (colours[g], ("-", "--", ":", "-.")[j % 4])
    summary = {g: summarise(runs) for g, runs in groups.items()}
    out.mkdir(parents=True, exist_ok=True)
    write_result(out / "compare.json", {"benchmark": NAME, "files": list(files), "groups": summary})
    return {
        "benchmark": NAME,
        "compare": list(curves),
        "png": str(plot(curves, out / "compare.png", styles)),
        "json": str(out / "compare.json"),
    }


def summarise(runs: list[tuple[Any, list[dict]]]) -> list[dict]:
    """Per step reached by any run: the seeds there and the mean / min / max of each score of
    every scored pair kind (the refined pose; ``levels`` per level), train seconds and pairs/s."""
    steps = sorted({p["step"] for _, pts in runs for p in pts})
    rows = []
    for step in steps:
        at = [
            (seed, next(p for p in pts if p["step"] == step))
            for seed, pts in runs
            if any(p["step"] == step for p in pts)
        ]
        row: dict[str, Any] = {"step": step, "seeds": [seed for seed, _ in at]}
        scored = [k for k, v in at[0][1].items() if isinstance(v, dict)]

        def spread(values: list) -> dict:
            v = [x for x in values if x is not None and np.isfinite(x)]
            return {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v))} if v else None

        for kind in scored:
            row[kind] = {m: spread([p[kind].get(m) for _, p in at]) for m in METRICS}
            levels = at[0][1][kind].get("levels") or {}
            row[kind]["levels"] = {
                lvl: {m: spread([(p[kind].get("levels") or {}).get(lvl, {}).get(m) for _, p in at]) for m in METRICS}
                for lvl in levels
            }
        row["train_s"] = spread([p.get("train_s") for _, p in at])
        row["pairs_per_s"] = spread([p.get("pairs_per_s") for _, p in at])
        rows.append(row)
    return rows
