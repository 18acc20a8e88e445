"""The rows of the paper's ablation tables (VI, VII, VIII and the 5 Hz setting of V), as overrides.

A row is a named set of dotted ``key=value`` overrides that can be put on top of *any* base
config: the demo recipe on a CPU (``dvlo4d study``), the paper config on a cluster
(``--emit-slurm``), or ``tiny.yaml`` in a test. Every row sets the four ablation axes the paper
varies (the local fuser, TIU on/off, T_s = ``data.sub_clip_len`` and T_h = ``model.history_len``),
so that a row differs from ``full`` in its own keys only, whatever the base's values of those keys
are. ``full`` is the paper model (SQF + TIU + CAL, T_s = 3, T_h = 30).

The YAML files under ``conf/experiment/ablation/`` are these rows on ``kitti_paper.yaml`` (plus a
run name, and for ``robust_5hz`` its 120-frame shards): :func:`yaml_overrides` gives what a file
must equal, and ``tests/research/test_ablation_configs.py`` checks every file against it.

Each row carries the paper's figures: the table, its mean t_rel / r_rel over KITTI 07-10 and the
relative change of t_rel against the full model (0.73 %).
"""

from __future__ import annotations

from dataclasses import dataclass, field

# The ablation axes, with the paper model's values (kitti_paper.yaml). Every row sets all of them.
AXES: dict[str, object] = {
    "model.fusion": "query",
    "model.use_tiu": True,
    "data.sub_clip_len": 3,
    "model.history_len": 30,
    "optim.sub_clips_per_step": 1,
}
PAPER_FULL_T_REL = 0.73
PAPER_FULL_R_REL = 0.37


@dataclass(frozen=True, eq=False)  # rows are singletons: hashed by identity
class Row:
    """One row of a paper table."""

    name: str
    table: str  # "Table VI", "Table VII", "Table VIII", "Table V"
    label: str  # the row as the paper prints it
    changes: dict[str, object] = field(default_factory=dict)  # the keys this row changes from the full model
    paper_t_rel: float | None = None  # mean t_rel (%) over KITTI 07-10 as printed
    paper_r_rel: float | None = None  # mean r_rel (deg / 100 m) as printed
    same_as: str | None = None  # the row trains exactly as this one (the paper prints the same numbers)
    in_study: bool = True  # trained by a default ``dvlo4d study`` (aliases and other settings: no)
    note: str = ""

    @property
    def overrides(self) -> dict[str, object]:
        """Every ablation axis at the full model's value, then this row's changes."""
        return {**AXES, **self.changes}

    @property
    def paper_change(self) -> float | None:
        """The paper's relative change of mean t_rel against the full model (0.34 = +34 %)."""
        if self.paper_t_rel is None:
            return None
        return self.paper_t_rel / PAPER_FULL_T_REL - 1.0


ROWS: tuple[Row, ...] = (
    Row(
        "full",
        "Table VI",
        "SQF + TIU + CAL (the paper model)",
        {},
        0.73,
        0.37,
        note="also Table VII 'Query-based' and Table VIII T_s = 3, T_h = 30",
    ),
    Row("no_sqf", "Table VI", "TIU + CAL, no SQF (LiDAR only)", {"model.fusion": "none"}, 0.98, 0.57),
    Row("no_tiu", "Table VI", "SQF + CAL, no TIU", {"model.use_tiu": False}, 0.92, 0.54),
    Row(
        "no_cal",
        "Table VI",
        "SQF + TIU, no CAL (T_s = 1)",
        {"data.sub_clip_len": 1},
        0.83,
        0.49,
        note="frame-to-frame loss; 3x the optimizer steps of T_s = 3 per clip",
    ),
    Row("fusion_query", "Table VII", "Query-based", {}, 0.73, 0.37, same_as="full", in_study=False),
    Row(
        "fusion_attention",
        "Table VII",
        "Attention",
        {"model.fusion": "attention", "model.fusion_window": 7},
        0.88,
        0.43,
    ),
    Row("fusion_cnn", "Table VII", "CNN", {"model.fusion": "cnn"}, 0.87, 0.46),
    Row(
        "fusion_clustering",
        "Table VII",
        "Clustering",
        {"model.fusion": "clustering", "model.cluster_region": [8, 27]},
        0.80,
        0.41,
    ),
    Row(
        "ts1_th30",
        "Table VIII",
        "T_s = 1, T_h = 30",
        {"data.sub_clip_len": 1},
        0.83,
        0.49,
        same_as="no_cal",
        in_study=False,
    ),
    Row(
        "ts1_th30_equal_steps",
        "Table VIII",
        "T_s = 1, T_h = 30, optimizer steps held equal [ours]",
        {"data.sub_clip_len": 1, "optim.sub_clips_per_step": 3},
        None,
        None,
        note="not in the paper: T_s = 1 with the gradients of 3 pairs per step, the steps of T_s = 3",
    ),
    Row("ts3_th15", "Table VIII", "T_s = 3, T_h = 15", {"model.history_len": 15}, 0.76, 0.40),
    Row("ts3_th45", "Table VIII", "T_s = 3, T_h = 45", {"model.history_len": 45}, 0.75, 0.39),
    Row(
        "robust_5hz",
        "Table V",
        "DVLO4D, 5Hz",
        {"data.frame_step": 2},
        0.75,
        0.39,
        in_study=False,
        note="trained and scored on pairs t-2 -> t (clips of twice the frames, dvlo4d evaluate --setting 5hz); "
        "not a paired row of the study, whose scoring is at 10 Hz",
    ),
)

BY_NAME: dict[str, Row] = {r.name: r for r in ROWS}
TABLES = {"table6": "Table VI", "table7": "Table VII", "table8": "Table VIII"}
# What a YAML of conf/experiment/ablation/ sets beyond its row (keys that only make sense on KITTI).
PAPER_EXTRA: dict[str, dict[str, object]] = {"robust_5hz": {"data.train_shards": "shards/kitti_train_120"}}


def yaml_name(row: Row) -> str:
    """The ``run.name`` of the row's file in conf/experiment/ablation/."""
    return "robust_5hz" if row.name == "robust_5hz" else f"ablation_{row.name}"


def yaml_overrides(row: Row) -> list[str]:
    """What ``conf/experiment/ablation/<row>.yaml`` must equal, as overrides of kitti_paper.yaml."""
    values = {**row.overrides, **PAPER_EXTRA.get(row.name, {}), "run.name": yaml_name(row)}
    return as_overrides(values)


def format_value(value: object) -> str:
    """A value as the right-hand side of an OmegaConf dotlist override."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(format_value(v) for v in value) + "]"
    return str(value)


def as_overrides(values: dict[str, object]) -> list[str]:
    return [f"{k}={format_value(v)}" for k, v in values.items()]


def row_overrides(row: Row | str) -> list[str]:
    """The row's dotted overrides for any base config."""
    row = BY_NAME[row] if isinstance(row, str) else row
    return as_overrides(row.overrides)


def select_rows(spec: str | None) -> list[Row]:
    """``--rows``: ``all`` (default: every row of the study, aliases and Table V left out),
    ``every`` (all rows, aliases included), ``table6`` / ``table7`` / ``table8`` (that table's
    study rows and ``full``), or row names separated by commas (exactly those: an array task of
    ``--emit-slurm`` trains one row). ``full``, the row every other is compared with, comes first
    when it is picked."""
    from dvlo4d.errors import ConfigError

    spec = (spec or "all").strip()
    picked: list[Row] = []
    for part in [p.strip() for p in spec.split(",") if p.strip()]:
        if part == "all":
            picked += [r for r in ROWS if r.in_study]
        elif part == "every":
            picked += list(ROWS)
        elif part in TABLES:
            picked += [BY_NAME["full"]] + [r for r in ROWS if r.table == TABLES[part] and r.in_study]
        elif part in BY_NAME:
            picked.append(BY_NAME[part])
        else:
            raise ConfigError(
                f"--rows: unknown row or group '{part}'; rows: {', '.join(BY_NAME)}; groups: all, "
                f"every, {', '.join(TABLES)}"
            )
    unique = list(dict.fromkeys(picked))
    return sorted(unique, key=lambda r: r.name != "full")


def describe_rows() -> str:
    """One line per row (``dvlo4d study --list-rows`` and the help)."""
    lines = []
    for r in ROWS:
        paper = "-" if r.paper_t_rel is None else f"{r.paper_t_rel:.2f}"
        plain = r.paper_change is None or "full" in (r.name, r.same_as)
        change = "" if plain else f" ({r.paper_change:+.0%})"
        keys = " ".join(as_overrides(r.changes)) or "(the paper model)"
        extra = f"; same runs as {r.same_as}" if r.same_as else ("" if r.in_study else "; not in the default study")
        lines.append(f"{r.name:22s} {r.table:10s} t_rel {paper:>4s}{change:8s} {keys}{extra}")
    return "\n".join(lines)
