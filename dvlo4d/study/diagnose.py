"""``dvlo4d study --diagnose``: which parts of a study's trained models their figures rest on.

For every finished run of the chosen rows (default ``full``) whose ``last.ckpt`` is still on
disk, the run's network is scored again under each test-time intervention of
:mod:`dvlo4d.evaluation.interventions` (image replaced by noise, memory emptied before every
pair, the Temporal Update skipped, the coarsest pose alone), on the validation and the held-out
sequences as the study scores them. ``none`` re-scores the network as trained: it must give the
study's own figure, which checks that the checkpoint is the scored network.

The ``image_noise`` record also holds how much of the fused features comes from the image
(:mod:`dvlo4d.evaluation.fusion_probe`), so that an unmoved pose can be told apart from an
image branch that contributes nothing. ``<out>/diagnosis.json`` holds one record per (row, seed, intervention) and is resumable like
``results.json``; ``<out>/diagnosis.md`` gives, per row and intervention, the mean t_rel/r_rel
over seeds and the paired difference to ``none`` with its 95 % t-interval.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from dvlo4d.study.results import Results
from dvlo4d.study.runner import World
from dvlo4d.study.stats import mean_sd, paired, seed_figures

FORMAT = "dvlo4d-study-diagnosis/1"
KEY = ("row", "seed", "intervention")


def diagnosis_results(out: Path) -> Results:
    return Results(Path(out) / "diagnosis.json", format=FORMAT, key=KEY)


def run_checkpoint(record: dict) -> Path:
    """Where a study run's final checkpoint is (``<run_dir>/checkpoints/last.ckpt``)."""
    return Path(record["run_dir"]) / "checkpoints" / "last.ckpt"


def diagnose_study(out: Path, world: World, rows: list[str], interventions: list[str]) -> dict:
    """Score every (run of ``rows``, intervention) not yet in ``<out>/diagnosis.json``; returns
    :func:`write_diagnosis`'s paths. A run whose checkpoint is gone is named and left out."""
    from dvlo4d.benchmarks.learning import score_sequences, sequence_sources
    from dvlo4d.checkpoint import load_checkpoint, load_trained
    from dvlo4d.evaluation.interventions import intervene

    study = Results(Path(out) / "results.json").load()
    diag = diagnosis_results(out)
    diag.begin(study["study"] or {})
    sources = {
        name: sequence_sources(held) for name, held in (("validation", world.validation), ("heldout", world.heldout))
    }
    held_sets = {"validation": world.validation, "heldout": world.heldout}
    for record in [r for r in study["records"] if r["row"] in rows]:
        todo = [i for i in interventions if not diag.has(record["row"], record["seed"], i)]
        if not todo:
            continue
        ckpt = run_checkpoint(record)
        if not ckpt.is_file():
            print(f"[diagnose] {record['row']}, seed {record['seed']}: {ckpt} is gone, left out", flush=True)
            continue
        trained = load_trained(ckpt)
        step = int(load_checkpoint(ckpt, "--trust-checkpoint", False, map_location="cpu").get("global_step", -1))
        for name in todo:
            tic = time.perf_counter()
            module = intervene(trained, name, seed=int(record["seed"]))
            scores = {which: score_sequences(module, held_sets[which], sources[which]) for which in held_sets}
            held, val = scores["heldout"], scores["validation"]
            extra = (
                {"image_dependence": _image_dependence(trained, world.heldout, sources["heldout"])}
                if name == "image_noise"
                else {}
            )
            diag.append(
                {
                    "row": record["row"],
                    "seed": record["seed"],
                    "intervention": name,
                    "t_rel_mean": held["t_rel_mean"],
                    "r_rel_mean": held["r_rel_mean"],
                    "t_rel": held["t_rel"],
                    "r_rel": held["r_rel"],
                    "t_err_pair_mean": held["t_err_pair_mean"],
                    "validation": {
                        k: val[k] for k in ("t_rel_mean", "r_rel_mean", "t_rel", "r_rel", "t_err_pair_mean")
                    },
                    "checkpoint": str(ckpt),
                    "checkpoint_step": step,
                    "run_steps": record["steps"],
                    "study_t_rel_mean": record["t_rel_mean"],
                    "study_t_err_pair_mean": record.get("t_err_pair_mean"),
                    "eval_s": round(time.perf_counter() - tic, 1),
                }
                | extra
            )
            print(
                f"[diagnose] {record['row']}, seed {record['seed']}, {name}: held-out t_rel "
                f"{_fmt(held['t_rel_mean'], 3)} % (as trained: {_fmt(record['t_rel_mean'], 3)} %), pair error "
                f"{_fmt(100 * held['t_err_pair_mean'], 2)} cm",
                flush=True,
            )
    return write_diagnosis(out, diag.load(), interventions)


def _image_dependence(trained, held, sources: dict) -> dict:
    """:func:`dvlo4d.evaluation.fusion_probe.image_dependence` of the first frame of each held-out
    sequence, per sequence."""
    from dvlo4d.evaluation.evaluate import eval_transform, sequence_chunks
    from dvlo4d.evaluation.fusion_probe import image_dependence

    transform = eval_transform(trained, "10hz", None)
    out = {}
    for seq, src in sources.items():
        batch, _ = next(sequence_chunks(src, transform, 2))
        out[seq] = image_dependence(trained.net, batch)
    return out


def _same(a: float | None, b: float | None) -> bool:
    """Equal to 1e-6 relative, NaN (null) equal to NaN."""
    a, b = (math.nan if x is None else x for x in (a, b))
    return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


def reproduces_study(record: dict) -> bool:
    """Whether a ``none`` record gives the study's own figures (t_rel, and the pair error where the
    study stored one): the checkpoint is then the network the study scored."""
    if not _same(record["t_rel_mean"], record["study_t_rel_mean"]):
        return False
    return record.get("study_t_err_pair_mean") is None or _same(
        record["t_err_pair_mean"], record["study_t_err_pair_mean"]
    )


def _fmt(x: float | None, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) and math.isfinite(x) else "n/a"


def summarize_diagnosis(data: dict, which: str = "heldout") -> list[dict]:
    """Per (row, intervention): seeds, mean/SD of t_rel and r_rel, paired differences to ``none``."""

    def value(r: dict, key: str) -> float | None:
        return (r if which == "heldout" else r.get("validation") or {}).get(key)

    out = []
    records = data["records"]
    for row in dict.fromkeys(r["row"] for r in records):
        mine = [r for r in records if r["row"] == row]
        keys = ("t_rel_mean", "r_rel_mean", "t_err_pair_mean")
        base = {key: {r["seed"]: value(r, key) for r in mine if r["intervention"] == "none"} for key in keys}
        for name in dict.fromkeys(r["intervention"] for r in mine):
            got = {key: {r["seed"]: value(r, key) for r in mine if r["intervention"] == name} for key in base}
            e_mean, _ = mean_sd([v for v in got["t_err_pair_mean"].values() if v is not None])
            reference = (base["t_rel_mean"], base["r_rel_mean"]) if name != "none" else (None, None)
            d_e = paired(base["t_err_pair_mean"], got["t_err_pair_mean"]) if name != "none" else None
            out.append(
                {
                    "row": row,
                    "intervention": name,
                    **seed_figures(got["t_rel_mean"], got["r_rel_mean"], *reference),
                    "t_err_pair_mean": e_mean,
                    "paired_t_err_pair": d_e.as_dict() if d_e else None,
                }
            )
    return out


def _table(rows: list[dict]) -> list[str]:
    lines = [
        "| row | intervention | seeds (which) | t_rel % (mean ± SD) | Δ t_rel vs none [95 % CI] | r_rel (mean ± SD) "
        "| Δ r_rel vs none | pair error cm | Δ pair error cm |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in rows:
        d_t, d_r, d_e = s["paired_t_rel"], s["paired_r_rel"], s["paired_t_err_pair"]
        delta_t = f"{_fmt(d_t['mean'])} [{_fmt(d_t['ci_low'])}, {_fmt(d_t['ci_high'])}]" if d_t else "-"
        delta_r = _fmt(d_r["mean"]) if d_r else "-"
        delta_e = _fmt(100 * d_e["mean"], 1) if d_e else "-"
        lines.append(
            f"| {s['row']} | {s['intervention']} | {len(s['seeds'])} ({', '.join(f's{x}' for x in s['seeds'])}) | "
            f"{_fmt(s['t_rel_mean'])} ± {_fmt(s['t_rel_sd'])} | {delta_t} | "
            f"{_fmt(s['r_rel_mean'])} ± {_fmt(s['r_rel_sd'])} | {delta_r} | {_fmt(100 * s['t_err_pair_mean'], 1)} | {delta_e} |"
        )
    return lines


def write_diagnosis(out: Path, data: dict, interventions: list[str] | None = None) -> dict:
    """``<out>/diagnosis.md`` from the diagnosis records (held-out, then validation)."""
    from dvlo4d.evaluation.interventions import INTERVENTIONS
    from dvlo4d.runtime.files import write_text

    lines = ["# Diagnosis: the full model's figures under test-time interventions", ""]
    lines += [f"* `{name}`: {text}" for name, text in INTERVENTIONS.items() if name in (interventions or INTERVENTIONS)]
    for which, title in (("heldout", "Held-out sequences (reported)"), ("validation", "Validation world (decisions)")):
        lines += ["", f"## {title}", "", *_table(summarize_diagnosis(data, which))]
    dependence = [r for r in data["records"] if r.get("image_dependence")]
    if dependence:
        lines += [
            "",
            "## How much of the fused features comes from the image (first frame of each held-out sequence)",
            "",
            "| row | seed | sequence | level | points seen | image gate | image term of F_G | F_L change under noise |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in dependence:
            for seq, levels in r["image_dependence"].items():
                lines += [
                    f"| {r['row']} | {r['seed']} | {seq} | {i} | {lv['points_seen']:.2f} | {lv['gate_image']:.2f} | "
                    f"{lv['image_term']:.2f} | {lv['noise_change']:.2f} |"
                    for i, lv in enumerate(levels)
                ]
    mismatch = [r for r in data["records"] if r["intervention"] == "none" and not reproduces_study(r)]
    if mismatch:
        lines += [
            "",
            "`none` differs from the study's figure for: "
            + ", ".join(f"{r['row']} seed {r['seed']}" for r in mismatch),
        ]
    path = Path(out) / "diagnosis.md"
    write_text(path, "\n".join(lines) + "\n")
    return {"diagnosis": str(Path(out) / "diagnosis.json"), "table": str(path), "mismatch": len(mismatch)}
