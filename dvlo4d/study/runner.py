"""Train rows x seeds with one fixed budget each, score each run, keep every finished run.

Order: seed by seed, and within a seed row by row (``full`` first), so that a study stopped
early holds complete paired sets for its first seeds. A finished (row, seed) is a record of the
results JSON (:mod:`dvlo4d.study.results`) and is never trained again; an unfinished one is
trained again from scratch with a ``--minutes`` budget (a clock cannot be resumed fairly) and
resumed from its ``last.ckpt`` with a ``--steps`` budget (the resume is exact). After every
record the table and the plot are written again, so a study killed at any point has both.

Each run is scored twice after training, with the memory banks carried over whole sequences as
``dvlo4d evaluate`` does (:func:`dvlo4d.benchmarks.learning.make_scorer`): on the validation
sequences (a world of its own seed; for decisions) and on the held-out sequences (the reported
table). The time spent scoring is not charged to the budget.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from dvlo4d.study.results import Results
from dvlo4d.study.rows import Row, row_overrides


@dataclass(frozen=True)
class Budget:
    """Training budget of every run: minutes of training time or optimizer steps (one of them)."""

    minutes: float | None = None
    steps: int | None = None

    def __post_init__(self) -> None:
        from dvlo4d.errors import ConfigError

        if (self.minutes is None) == (self.steps is None):
            raise ConfigError("give the budget of each run as --minutes M or --steps N (one of them)")
        if (self.minutes is not None and self.minutes <= 0) or (self.steps is not None and self.steps < 1):
            raise ConfigError("--minutes must be > 0 and --steps >= 1")

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}

    def label(self) -> str:
        return f"{self.minutes:g} min" if self.minutes is not None else f"{self.steps} steps"


@dataclass
class World:
    """Where the runs train and what scores them.

    ``make_config(overrides)`` composes the base config (with the world's shards) and
    ``overrides``; ``validation`` and ``heldout`` are :class:`dvlo4d.benchmarks.learning.HeldOut`
    sets; ``describe`` is stored in the results JSON."""

    make_config: Callable[[list[str]], Any]
    validation: Any
    heldout: Any
    describe: dict
    probe_frames: int = 21


@dataclass
class StudySpec:
    out: Path
    rows: list[Row]
    seeds: list[int]
    budget: Budget
    overrides: list[str]  # the user's, for every row (the row's own keys are put after them)
    config: str  # the base config, as given

    def meta(self, world: World) -> dict:
        """What every run of the study shares; a resumed study must match it."""
        return {
            "config": self.config,
            "budget": self.budget.as_dict(),
            "overrides": list(self.overrides),
            "preset": world.describe.get("preset"),
            "world": world.describe,
        }

    def runs(self) -> list[tuple[Row, int]]:
        return [(row, seed) for seed in self.seeds for row in self.rows]


def _budget_callback():
    import lightning as L

    class StudyBudget(L.Callback):
        """Stops training at the budget: optimizer steps (``trainer.global_step``, restored on a
        resume) or training time of this start. Counts the pairs trained."""

        def __init__(self, budget: Budget):
            self.budget = budget
            self.pairs = 0
            self.train_s = 0.0
            self.resumed_at_step = 0
            self._t0 = 0.0

        def on_train_start(self, trainer, pl_module) -> None:
            self._t0 = time.perf_counter()
            self.resumed_at_step = int(trainer.global_step)  # > 0: this start went on from last.ckpt
            if self.budget.steps is not None and trainer.global_step >= self.budget.steps:
                trainer.should_stop = True

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            self.pairs += batch.clips * batch.pairs * trainer.world_size
            self.train_s = time.perf_counter() - self._t0
            if self.budget.steps is not None:
                done = trainer.global_step >= self.budget.steps
            else:
                done = self.train_s >= self.budget.minutes * 60
            if trainer.strategy.broadcast(done, src=0):
                trainer.should_stop = True

    return StudyBudget


class StudyInterrupted(Exception):
    """A run stopped before its budget (a signal, trainer.max_time): the study stops, unrecorded."""


def run_name(row: Row, seed: int) -> str:
    return f"{row.name}-s{seed}"


def train_and_score(spec: StudySpec, world: World, row: Row, seed: int, progress: bool = False) -> dict:
    """One run: train ``row`` with ``seed`` within the budget, score it, return its record."""
    from dvlo4d.benchmarks.learning import make_scorer
    from dvlo4d.runtime.provenance import code_provenance
    from dvlo4d.training.train import fit, run_dir

    t0 = time.perf_counter()
    overrides = [
        f"run.root={spec.out / 'runs'}",
        f"run.name={run_name(row, seed)}",
        f"run.seed={seed}",
        f"trainer.enable_progress_bar={progress}",
        *spec.overrides,
        *row_overrides(row),
    ]
    if spec.budget.steps is not None:
        overrides.append("run.ckpt_path=last")  # an interrupted run goes on from its last checkpoint
    cfg = world.make_config(overrides)
    root = run_dir(cfg)
    if spec.budget.steps is None and root.exists():  # a run killed part-way: its clock cannot be resumed
        shutil.rmtree(root)
    budget = _budget_callback()(spec.budget)
    trainer, module = fit(cfg, extra_callbacks=[budget])
    from dvlo4d.training.callbacks import PreemptionHandler

    handler = next((c for c in trainer.callbacks if isinstance(c, PreemptionHandler)), None)
    if handler is not None and handler.reason is not None:  # a signal or trainer.max_time, last.ckpt saved
        raise StudyInterrupted(
            f"{row.name}, seed {seed}: training stopped by {handler.reason} at step "
            f"{trainer.global_step} before its budget; not recorded (run the same command "
            f"again: "
            + ("it resumes from last.ckpt)" if spec.budget.steps else "it trains this run again from the start)")
        )
    if str(cfg.trainer.accelerator) != "cpu":
        import torch

        if torch.cuda.is_available():
            module = module.cuda()  # Lightning hands the module back on the CPU
    tic = time.perf_counter()
    scores = {}
    for name, held in (("validation", world.validation), ("heldout", world.heldout)):
        print(
            f"[study] {row.name}, seed {seed}: trained {trainer.global_step} steps in {budget.train_s / 60:.1f} min; "
            f"scoring the {name} sequences {', '.join(held.sequences)}",
            flush=True,
        )
        scores[name] = make_scorer(held, world.probe_frames)(module)
    eval_s = time.perf_counter() - tic
    held, val = scores["heldout"], scores["validation"]
    return {
        "row": row.name,
        "seed": seed,
        # the reported figures: the held-out sequences
        "t_rel_mean": held["t_rel_mean"],
        "r_rel_mean": held["r_rel_mean"],
        "t_rel": held["t_rel"],
        "r_rel": held["r_rel"],
        "ratio_to_mean_velocity": held["ratio"],
        "t_err_pair_mean": held["t_err_pair_mean"],
        # for decisions: the validation world
        "validation": {k: val[k] for k in ("t_rel_mean", "r_rel_mean", "t_rel", "r_rel")}
        | {"ratio_to_mean_velocity": val["ratio"]},
        "probe": held["probe"],
        "budget": spec.budget.as_dict(),
        "steps": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "pairs_seen": budget.pairs,  # by this start (a resumed run: since resumed_at_step)
        "resumed_at_step": budget.resumed_at_step,
        "train_s": round(budget.train_s, 1),
        "eval_s": round(eval_s, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "overrides": row_overrides(row),
        "run_dir": str(root),
        "code": code_provenance(),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def run_study(
    spec: StudySpec,
    world: World,
    progress: bool = False,
    after_run: Callable[[dict], None] | None = None,
    train: Callable[..., dict] = train_and_score,
) -> dict:
    """Train every (row, seed) of ``spec`` not yet in ``<out>/results.json``, appending each record
    as it finishes; returns the report's figures (:func:`dvlo4d.study.report.write_report`).
    ``after_run(record)`` is called after each new record (tests stop the study there)."""
    from dvlo4d.study.report import write_report

    results = Results(spec.out / "results.json")
    results.begin(spec.meta(world))
    todo = [(row, seed) for row, seed in spec.runs() if not results.has(row.name, seed)]
    done = len(spec.runs()) - len(todo)
    print(
        f"[study] {len(spec.rows)} rows x {len(spec.seeds)} seeds at {spec.budget.label()} each: "
        f"{done} finished, {len(todo)} to train -> {results.path}",
        flush=True,
    )
    for i, (row, seed) in enumerate(todo):
        if results.has(row.name, seed):  # another process (an array task) finished it meanwhile
            continue
        print(f"[study] run {done + i + 1}/{len(spec.runs())}: {row.name}, seed {seed}", flush=True)
        try:
            record = train(spec, world, row, seed, progress=progress)
        except StudyInterrupted as exc:
            print(f"[study] stopped: {exc}", flush=True)
            return write_report(spec.out, results.load(), [r.name for r in spec.rows]) | {"interrupted": str(exc)}
        if results.append(record):
            print(
                f"[study] {row.name} seed {seed}: held-out t_rel {_fmt(record['t_rel_mean'])} %, r_rel "
                f"{_fmt(record['r_rel_mean'])} deg/100m after {record['steps']} steps "
                f"({record['train_s'] / 60:.1f} min)",
                flush=True,
            )
        write_report(spec.out, results.load(), [r.name for r in spec.rows])
        if after_run is not None:
            after_run(record)
    return write_report(spec.out, results.load(), [r.name for r in spec.rows])


def _fmt(x: Any) -> str:
    return f"{x:.3f}" if isinstance(x, (int, float)) and math.isfinite(x) else "n/a"
