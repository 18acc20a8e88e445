"""The study's statistics: mean and spread over seeds, paired differences to the full model with a
95 % t-interval and a two-sided sign test. Plain Python (no SciPy), so that anyone can recompute
the table from the results JSON with the same few lines."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

# Student's t, 97.5 % quantile, 1..30 degrees of freedom (two-sided 95 % interval)
_T975 = (
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
)
_Z975 = 1.959964


def t975(df: int) -> float:
    """The 97.5 % quantile of Student's t with ``df`` degrees of freedom (a table up to 30, then
    the Cornish-Fisher expansion around the normal quantile, within 1e-3)."""
    if df < 1:
        return math.nan
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def mean_sd(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (NaN with fewer than two values)."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    m = sum(values) / n
    sd = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1)) if n > 1 else math.nan
    return m, sd


def sign_test_p(diffs: list[float]) -> float:
    """Two-sided sign test of median difference 0: ties (0) are dropped; 1.0 without data."""
    pos = sum(1 for d in diffs if d > 0)
    neg = sum(1 for d in diffs if d < 0)
    n = pos + neg
    if n == 0:
        return 1.0
    k = min(pos, neg)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


@dataclass
class Paired:
    """Row minus full model over the seeds both finished."""

    seeds: list[int]
    diffs: list[float]  # row - full, per seed, in the seeds' order
    mean: float
    sd: float
    ci_low: float  # 95 % t-interval of the mean difference (NaN with one seed)
    ci_high: float
    sign_p: float  # two-sided sign test
    positive: int  # seeds where the row is worse (larger error) than the full model
    full_mean: float  # the full model's mean over the same seeds
    relative: float  # mean / full_mean

    def as_dict(self) -> dict:
        return asdict(self)


def paired(full: dict[int, float], row: dict[int, float]) -> Paired | None:
    """Paired differences ``row[s] - full[s]`` over the seeds in both (None when none is shared)."""
    seeds = sorted(s for s in row if s in full and finite(row[s]) and finite(full[s]))
    if not seeds:
        return None
    diffs = [row[s] - full[s] for s in seeds]
    m, sd = mean_sd(diffs)
    half = t975(len(diffs) - 1) * sd / math.sqrt(len(diffs)) if len(diffs) > 1 else math.nan
    base = sum(full[s] for s in seeds) / len(seeds)
    return Paired(
        seeds,
        diffs,
        m,
        sd,
        m - half,
        m + half,
        sign_test_p(diffs),
        sum(d > 0 for d in diffs),
        base,
        m / base if base else math.nan,
    )


def finite(x: object) -> bool:
    """A number that is neither NaN nor infinite (None and other types are not)."""
    return isinstance(x, (int, float)) and math.isfinite(x)


def seed_figures(
    t_rel: dict[int, float | None],
    r_rel: dict[int, float | None],
    ref_t_rel: dict[int, float | None] | None = None,
    ref_r_rel: dict[int, float | None] | None = None,
) -> dict:
    """One group of runs (a study row, a diagnosis intervention), each dict keyed by seed: the
    seeds, mean ± sample SD of t_rel and r_rel over the finite values, and the paired differences
    to the reference group (None without a reference or a shared seed)."""
    t_mean, t_sd = mean_sd([v for v in t_rel.values() if finite(v)])
    r_mean, r_sd = mean_sd([v for v in r_rel.values() if finite(v)])
    d_t = paired(ref_t_rel, t_rel) if ref_t_rel is not None else None
    d_r = paired(ref_r_rel, r_rel) if ref_r_rel is not None else None
    return {
        "seeds": sorted(t_rel),
        "t_rel_mean": t_mean,
        "t_rel_sd": t_sd,
        "r_rel_mean": r_mean,
        "r_rel_sd": r_sd,
        "paired_t_rel": d_t.as_dict() if d_t else None,
        "paired_r_rel": d_r.as_dict() if d_r else None,
    }
