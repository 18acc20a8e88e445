"""The study's table (Markdown) and plot (PNG), computed from the results JSON alone.

Per row: the seeds finished, mean and spread (sample SD) over seeds of t_rel and r_rel on the
held-out sequences; the paired difference to ``full`` (per seed, the row's t_rel minus the full
model's of the same seed) with its 95 % t-interval, the relative change (mean difference / the
full model's mean over the same seeds) and a two-sided sign test; beside it the paper's t_rel and
relative change; the verdict says whether the interval lies above 0 (the row is worse than
the full model), below it (better) or holds it (no measurable effect). The validation figures (decisions) get the same table below the reported one.

A last table reads the pair probes of every run (:mod:`dvlo4d.evaluation.probe`, held-out pairs with
empty memory banks): whether a row *measures* the motion along the track or guesses it. A row can
score a fair t_rel with a speed prior alone (a constant forward motion near the sequences' mean);
its identical pairs then move as far as its real ones and its forward motion does not follow the
truth (correlation near 0).
"""

from __future__ import annotations

from pathlib import Path

from dvlo4d.evaluation.probe import PairProbe
from dvlo4d.runtime.files import write_text
from dvlo4d.study.rows import BY_NAME, PAPER_FULL_T_REL
from dvlo4d.study.stats import finite, mean_sd, seed_figures

WHICH = {"heldout": "held-out sequences (reported)", "validation": "validation world (decisions)"}


def _value(record: dict, which: str, key: str) -> float | None:
    src = record if which == "heldout" else record.get("validation") or {}
    return src.get(key)


def summarize(data: dict, order: list[str] | None = None, which: str = "heldout") -> list[dict]:
    """One dict per row that has records, in ``order`` (then any other row of the file)."""
    records = data["records"]
    names = list(dict.fromkeys([*(order or []), *(r["row"] for r in records)]))
    per = {n: {r["seed"]: r for r in records if r["row"] == n} for n in names}
    full_t = {s: _value(r, which, "t_rel_mean") for s, r in per.get("full", {}).items()}
    full_r = {s: _value(r, which, "r_rel_mean") for s, r in per.get("full", {}).items()}
    out = []
    for name in names:
        if not per[name]:
            continue
        t = {s: _value(r, which, "t_rel_mean") for s, r in per[name].items()}
        r_ = {s: _value(r, which, "r_rel_mean") for s, r in per[name].items()}
        row = BY_NAME.get(name)
        reference = (full_t, full_r) if name != "full" else (None, None)
        out.append(
            {
                "row": name,
                "table": row.table if row else "?",
                **seed_figures(t, r_, *reference),
                "paper_t_rel": row.paper_t_rel if row else None,
                "paper_change": (row.paper_change if row and name != "full" else None),
                "steps_mean": sum(r["steps"] for r in per[name].values()) / len(per[name]),
            }
        )
    return out


def _f(v: object, fmt: str = ".3f") -> str:
    return format(v, fmt) if finite(v) else "-"


def _interval(d: dict | None) -> str:
    if not d:
        return ""
    return f"{_f(d['mean'], '+.3f')} [{_f(d['ci_low'], '+.3f')}, {_f(d['ci_high'], '+.3f')}]"


def verdict(d: dict | None) -> str:
    """What the paired 95 % interval of Δ t_rel (row - full) says: ``worse`` than full when it
    lies above 0 (what the row removes or changes helps here), ``better`` below 0, ``no measurable
    effect`` when it holds 0, ``too few seeds`` without an interval (under 2 pairs)."""
    if not d or not (finite(d["ci_low"]) and finite(d["ci_high"])):
        return "too few seeds"
    if d["ci_low"] > 0:
        return "worse"
    if d["ci_high"] < 0:
        return "better"
    return "no measurable effect"


def markdown(summary: list[dict], title: str) -> str:
    lines = [
        f"### {title}",
        "",
        "| row | table | seeds | steps | t_rel % (mean ± sd) | r_rel deg/100m | Δ t_rel per seed "
        "| Δ t_rel vs full [95 % CI] | relative | verdict | sign test p (worse/n) | Δ r_rel [95 % CI] | paper t_rel "
        "| paper change |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        d = s["paired_t_rel"]
        if d:
            per_seed = ", ".join(f"s{seed}: {x:+.2f}" for seed, x in zip(d["seeds"], d["diffs"]))
            delta, rel, word = _interval(d), _f(d["relative"], "+.1%"), verdict(d)
            sign = f"{d['sign_p']:.3f} ({d['positive']}/{len(d['diffs'])})"
        else:
            per_seed, delta, rel, word, sign = (
                ("", "(reference)", "", "", "") if s["row"] == "full" else ("", "no finite pair", "", "", "")
            )
        paper = _f(s["paper_t_rel"], ".2f")
        change = _f(s["paper_change"], "+.1%") if s["row"] != "full" else "(reference)"
        lines.append(
            f"| {s['row']} | {s['table']} | {len(s['seeds'])} | {s['steps_mean']:.0f} | "
            f"{_f(s['t_rel_mean'])} ± {_f(s['t_rel_sd'])} | {_f(s['r_rel_mean'])} ± {_f(s['r_rel_sd'])} | "
            f"{per_seed} | {delta} | {rel} | {word} | {sign} | {_interval(s['paired_r_rel'])} | {paper} | {change} |"
        )
    return "\n".join(lines)


def probe_summary(data: dict, order: list[str] | None = None) -> list[dict]:
    """Per row with probed runs, over its seeds: mean and SD of the forward motion's correlation
    with the truth, the mean true and predicted forward motion [m], the mean forward motion of the
    reversed pairs and the mean |t| of identical pairs, and how many seeds register the pair
    (:attr:`~dvlo4d.evaluation.probe.PairProbe.registers`)."""
    records = [r for r in data["records"] if r.get("probe")]
    names = list(dict.fromkeys([*(order or []), *(r["row"] for r in records)]))
    out = []
    for name in names:
        probes = [PairProbe(**r["probe"]) for r in records if r["row"] == name]
        if not probes:
            continue
        corr, corr_sd = mean_sd([p.forward_corr for p in probes if finite(p.forward_corr)])
        out.append(
            {
                "row": name,
                "seeds": len(probes),
                "forward_corr_mean": corr,
                "forward_corr_sd": corr_sd,
                **{
                    key: sum(getattr(p, key) for p in probes) / len(probes)
                    for key in ("true_forward", "forward", "reversed_forward", "identical_translation")
                },
                "registering": sum(p.registers for p in probes),
            }
        )
    return out


def probe_markdown(summary: list[dict]) -> str:
    """The table of :func:`probe_summary`."""
    lines = [
        "### pair probes (held-out pairs, empty memory): does the row measure the motion?",
        "",
        "| row | seeds | forward corr with truth (mean ± sd) | true forward m | forward m | reversed pairs m "
        "| identical pairs \\|t\\| m | seeds that register |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['row']} | {s['seeds']} | {_f(s['forward_corr_mean'], '.2f')} ± {_f(s['forward_corr_sd'], '.2f')} | "
            f"{_f(s['true_forward'], '.2f')} | {_f(s['forward'], '.2f')} | {_f(s['reversed_forward'], '+.2f')} | "
            f"{_f(s['identical_translation'], '.2f')} | {s['registering']}/{s['seeds']} |"
        )
    return "\n".join(lines)


def plot(summary: list[dict], data: dict, path: Path) -> Path:
    """Left: t_rel per row, every seed a dot, the mean a bar. Right: the relative change of t_rel
    against full (mean and 95 % interval) beside the paper's."""
    from dvlo4d.evaluation.viz import new_figure, save_figure

    fig = new_figure((12.0, 4.8))
    ax, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    names = [s["row"] for s in summary]
    for i, s in enumerate(summary):
        vals = [r["t_rel_mean"] for r in data["records"] if r["row"] == s["row"] and finite(r["t_rel_mean"])]
        ax.bar(i, s["t_rel_mean"] if finite(s["t_rel_mean"]) else 0.0, color="C0", alpha=0.35)
        ax.plot([i] * len(vals), vals, "o", color="C0", ms=4)
    ax.set_xticks(range(len(names)), names, rotation=40, ha="right", fontsize=8)
    ax.set_ylabel("held-out t_rel (%)")
    ax.set_title("t_rel per row (dots: seeds)")
    others = [s for s in summary if s["row"] != "full"]
    for i, s in enumerate(others):
        d = s["paired_t_rel"]
        if d and finite(d["relative"]):
            yerr = None
            if finite(d["ci_low"]) and finite(d["ci_high"]):
                scale = 100 / d["full_mean"]
                yerr = [[(d["mean"] - d["ci_low"]) * scale], [(d["ci_high"] - d["mean"]) * scale]]
            ax2.errorbar(
                i - 0.12,
                d["relative"] * 100,
                yerr=yerr,
                fmt="o",
                color="C0",
                capsize=3,
                label="measured" if i == 0 else None,
            )
        if finite(s["paper_change"]):
            ax2.plot(i + 0.12, s["paper_change"] * 100, "s", color="C3", label="paper" if i == 0 else None)
    ax2.axhline(0.0, color="grey", lw=0.8)
    ax2.set_xticks(range(len(others)), [s["row"] for s in others], rotation=40, ha="right", fontsize=8)
    ax2.set_ylabel(f"t_rel change vs full (%); paper full = {PAPER_FULL_T_REL}")
    ax2.set_title("paired change vs full (95 % t-interval)")
    if others:
        ax2.legend(fontsize=8)
    for a in (ax, ax2):
        a.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return save_figure(fig, path)


def write_report(out: Path, data: dict, order: list[str] | None = None) -> dict:
    """``<out>/table.md`` and ``<out>/study.png`` from the results; returns the figures."""
    out = Path(out)
    summaries = {w: summarize(data, order, w) for w in WHICH}
    study = data.get("study") or {}
    budget = ", ".join(f"{k} {v}" for k, v in (study.get("budget") or {}).items())
    head = [
        f"# dvlo4d study: {study.get('config', '?')}, {budget} per run",
        "",
        f"{len(data['records'])} finished runs; overrides: {' '.join(study.get('overrides') or []) or 'none'}. "
        "Δ = row minus full over the seeds both finished (paired); relative = mean Δ / full's mean over "
        "those seeds; the paper's figures are KITTI 07-10 after 300 epochs.",
        "",
    ]
    probes = probe_summary(data, order)
    text = "\n".join(head + [markdown(summaries[w], WHICH[w]) + "\n" for w in WHICH])
    if probes:
        text += "\n" + probe_markdown(probes) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "table.md", text)
    png = plot(summaries["heldout"], data, out / "study.png") if data["records"] else None
    return {
        "results": str(out / "results.json"),
        "table": str(out / "table.md"),
        "png": str(png) if png else None,
        "rows": summaries["heldout"],
        "validation_rows": summaries["validation"],
        "probes": probes,
    }
