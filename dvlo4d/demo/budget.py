"""The demo's time budget: what ``--minutes`` has to pay for, planned before anything runs and
followed as the run measures the machine.

``dvlo4d demo --minutes M`` ends within ``M`` minutes plus :func:`margin_s` (the larger of 1 minute
and 10 %), or refuses at once, saying what it cannot fit. The parts (seconds):

    world (first run only) + shards (first run only) + training + final evaluation

The training phase gets what is left; it holds the held-out evaluation points (charged to it) and
is enforced by Lightning's ``max_time`` between batches. The final evaluation (the network, KISS-ICP,
the pair probes, plots) is reserved from :class:`Costs`, rates measured on the project's 2-core
machine while other jobs ran (a quiet machine is faster, so they err on the safe side).

A busy machine can be many times slower than those rates (three other jobs on 2 cores: 10-30x),
so :class:`LiveBudget` follows the plan with the speed it measures as the run goes:

* the world and the shards: measured against their plan (a slowdown that later phases inherit);
* before the first training batch, one chunk of held-out pairs through the network measures the
  evaluation rate (seconds per pair, on the threads evaluation uses); every held-out point
  measures it again;
* held-out points during training each get at most :data:`HELDOUT_SHARE` of the training phase
  (all of them together); a point is shortened to the frames that fit (the same count for every
  point, so the curve compares like with like), dropped when fewer than :data:`MIN_POINT_FRAMES`
  fit, and stopped after its first chunk when it runs slower than predicted;
* training stops at the first batch after which the final evaluation at the measured rates
  would no longer fit before the deadline (capped at :data:`FINAL_SHARE` of what is left
  after the world and the shards: a slow machine then shortens the final evaluation too);
* the final evaluation takes what is left: whole held-out sequences when they fit, else their
  first frames (at least :data:`MIN_FINAL_FRAMES`), KISS-ICP and the pair probes only when they fit;
* the end line says whether the run kept its promise (budget + :func:`margin_s`) and, when not,
  by how much and which phases ran over their plan (:meth:`LiveBudget.report`).

All of it reads one injected clock (``clock``), so tests drive it with a slowed clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from dvlo4d.errors import ConfigError

MIN_TRAIN_S = 30.0  # below this the run trains a handful of steps: refused (Lightning's max_time floor too)
HELDOUT_SHARE = 0.2  # the held-out points during training take at most this share of the training phase
# a held-out point shorter than this per sequence is dropped instead: the demo world's held-out paths
# cover ~0.5-0.8 m per frame, so fewer frames hold no 100 m segment (t_rel NaN) and the point would
# only take time from training
MIN_POINT_FRAMES = 150
MIN_FINAL_FRAMES = 100  # the final evaluation scores at least this many frames per sequence
FINAL_SHARE = 0.4  # at most this share of the time after world and shards is held back for the final evaluation
PROBE_PAIRS_PER_SEQUENCE = 60  # the pair probes: 3 stretches of 21 frames per held-out sequence


class BudgetError(ConfigError):
    """The demo's budget cannot hold what it must do."""


@dataclass(frozen=True)
class Costs:
    """Seconds per unit on the project's 2-core machine (measured while busy, see module doc)."""

    world_s_per_frame: float = 0.10  # synthetic world: ray casting + PNG/velodyne writing
    shards_s_per_frame: float = 0.02  # clip + sequence shards
    eval_s_per_pair: float = 0.04  # the network over a whole held-out sequence, batch 1
    kiss_icp_s_per_frame: float = 0.03  # KISS-ICP (only when the package is installed)
    fixed_s: float = 20.0  # loading a checkpoint, the pair probes, table, plots, Trainer start-up
    # the demo recipe's optimizer steps per second of training, held-out points excluded (docs/DEMO.md's
    # run on a quiet machine: 201 steps in 4.6 min); what a budget's training is planned to reach
    train_steps_per_s: float = 0.7


def planned_steps(train_s: float, costs: Costs = Costs()) -> int:
    """The optimizer steps a training phase of ``train_s`` (held-out points included, at most
    :data:`HELDOUT_SHARE` of it) reaches at :attr:`Costs.train_steps_per_s`."""
    return int(train_s * (1.0 - HELDOUT_SHARE) * costs.train_steps_per_s)


def margin_s(minutes: float) -> float:
    """How far past ``minutes`` a run may end: max(60 s, 10 % of the budget)."""
    return max(60.0, 0.1 * minutes * 60.0)


@dataclass(frozen=True)
class BudgetPlan:
    """Seconds for each part of one demo run."""

    budget_s: float
    world_s: float
    shards_s: float
    final_s: float  # final evaluation reserve
    train_s: float  # what is left for training (held-out evaluation points included)
    network_eval_s: float = 0.0  # the network's part of final_s (one pass over the held-out pairs)

    def summary(self) -> str:
        parts = [
            f"world {self.world_s:.0f} s" if self.world_s else "world reused",
            f"shards {self.shards_s:.0f} s" if self.shards_s else "shards reused",
            f"training {self.train_s:.0f} s",
            f"final evaluation {self.final_s:.0f} s",
        ]
        return (
            f"budget {self.budget_s / 60:g} min (ends within +{margin_s(self.budget_s / 60) / 60:.1f} min): "
            + ", ".join(parts)
        )


def final_eval_s(heldout_pairs: int, heldout_frames: int, kiss_icp: bool, costs: Costs = Costs()) -> float:
    """Reserve for the final evaluation: the network over the held-out pairs, KISS-ICP over their
    frames when it runs, and :attr:`Costs.fixed_s`."""
    return (
        costs.fixed_s
        + heldout_pairs * costs.eval_s_per_pair
        + (heldout_frames * costs.kiss_icp_s_per_frame if kiss_icp else 0.0)
    )


def plan_budget(
    minutes: float,
    world_frames_todo: int,
    shard_frames_todo: int,
    heldout_pairs: int,
    heldout_frames: int,
    kiss_icp: bool,
    costs: Costs = Costs(),
) -> BudgetPlan:
    """The plan of a run of ``minutes`` that still has to generate ``world_frames_todo`` frames
    and shard ``shard_frames_todo``; :class:`BudgetError` (saying what does not fit and the
    smallest budget that would) when less than :data:`MIN_TRAIN_S` would be left to train."""
    budget = minutes * 60.0
    world = world_frames_todo * costs.world_s_per_frame
    shards = shard_frames_todo * costs.shards_s_per_frame
    final = final_eval_s(heldout_pairs, heldout_frames, kiss_icp, costs)
    plan = BudgetPlan(
        budget, world, shards, final, budget - world - shards - final, heldout_pairs * costs.eval_s_per_pair
    )
    if plan.train_s < MIN_TRAIN_S:
        need = (world + shards + final + MIN_TRAIN_S) / 60.0
        again = (final + MIN_TRAIN_S) / 60.0
        raise BudgetError(
            f"--minutes {minutes:g} cannot fit the demo: "
            + (f"the synthetic world ({world_frames_todo} frames) takes ~{world:.0f} s, " if world else "")
            + (f"its shards ~{shards:.0f} s, " if shards else "")
            + f"the final evaluation ~{final:.0f} s, and training needs at least {MIN_TRAIN_S:.0f} s: "
            f"use --minutes {_ceil_half(need):g} or more"
            + (f" (later runs reuse the world: --minutes {_ceil_half(again):g} fits them)" if world or shards else "")
        )
    return plan


def check_left(minutes: float, elapsed_s: float, final_s: float) -> float:
    """Training seconds left after the world and the shards took ``elapsed_s``; :class:`BudgetError`
    when they took so long that less than :data:`MIN_TRAIN_S` is left (what they wrote is kept)."""
    left = minutes * 60.0 - elapsed_s - final_s
    if left < MIN_TRAIN_S:
        raise BudgetError(
            f"--minutes {minutes:g}: the world and the shards took {elapsed_s:.0f} s (more than planned: a busy "
            f"machine?), leaving {max(left, 0):.0f} s to train after the final evaluation's ~{final_s:.0f} s. "
            f"They are kept; run again (they are reused) or give more --minutes"
        )
    return left


def heldout_points_s(train_s: float, minutes: float) -> list[float]:
    """Training-time offsets [s] of the held-out evaluations during training: evenly spread,
    ``clamp(round(minutes / 10), 2, 8)`` of them (with the final evaluation at least 3 points;
    each costs one pass over the held-out sequences, ~4 % of a 10-minute budget)."""
    n = min(max(round(minutes / 10), 2), 8)
    return [train_s * k / (n + 1) for k in range(1, n + 1)]


def _ceil_half(minutes: float) -> float:
    """Rounded up to the next half minute."""
    return -(-minutes * 2 // 1) / 2


@dataclass
class Phase:
    """One measured part of a run."""

    name: str
    planned_s: float
    actual_s: float = math.nan

    @property
    def over(self) -> float:
        """How many times its plan the phase took (NaN while it runs or without a plan)."""
        return self.actual_s / self.planned_s if self.planned_s > 0 and math.isfinite(self.actual_s) else math.nan


@dataclass(frozen=True)
class FinalPlan:
    """What the final evaluation does within the time left."""

    frames: int | None  # frames scored per held-out sequence (None: whole sequences)
    kiss_icp: bool
    probes: bool
    predicted_s: float
    sequences: int | None = None  # how many of the held-out sequences, in order (None: all)

    def notes(self, heldout_frames: int, of: int | None = None) -> list[str]:
        out = []
        if self.sequences is not None and of is not None and self.sequences < of:
            out.append(
                f"the final evaluation scored {self.sequences} of the {of} held-out sequences"
                + (" (whole)" if self.frames is None else "")
            )
        if self.frames is not None:
            out.append(
                f"{'it was' if self.sequences == 1 else 'they were'} scored on the first {self.frames} of "
                f"{heldout_frames} frames"
            )
        if not self.kiss_icp:
            out.append("KISS-ICP was left out")
        if not self.probes:
            out.append("the pair probes were left out")
        return out


@dataclass
class LiveBudget:
    """The plan of one run (:class:`BudgetPlan`) followed with the speeds it measures (module
    docstring). ``heldout_pairs``/``heldout_frames``: all held-out sequences together;
    ``sequences``: how many; ``clock``: seconds, ``time.monotonic`` unless a test slows it."""

    plan: BudgetPlan
    heldout_frames: int
    sequences: int
    kiss_icp: bool
    costs: Costs = Costs()
    clock: Callable[[], float] = time.monotonic
    start: float | None = None
    eval_s_per_pair: float = math.nan  # measured (NaN: not yet; the plan's rate is used)
    phases: list[Phase] = field(default_factory=list)
    adapted: list[str] = field(default_factory=list)  # what the run changed to keep the budget
    point_frames: int | None = None  # frames per sequence of every held-out point during training
    train_end: float | None = None  # clock value at which the training phase must end (set by begin_training)
    _heldout_spent: float = 0.0

    def __post_init__(self) -> None:
        if self.start is None:
            self.start = self.clock()
        self._phase_start = self.clock()

    # -------------------------------------------------------------- measuring

    @property
    def deadline(self) -> float:
        return self.start + self.plan.budget_s

    def left_s(self) -> float:
        return self.deadline - self.clock()

    def elapsed_s(self) -> float:
        return self.clock() - self.start

    def begin(self, name: str, planned_s: float) -> Phase:
        """A phase starts now; :meth:`end` closes the last one begun."""
        phase = Phase(name, planned_s)
        self.phases.append(phase)
        self._phase_start = self.clock()
        return phase

    def end(self) -> Phase:
        phase = self.phases[-1]
        phase.actual_s = self.clock() - self._phase_start
        return phase

    def measured_eval(self, pairs: int, seconds: float) -> None:
        """``pairs`` held-out pairs took ``seconds``: the evaluation rate from now on."""
        if pairs > 0 and seconds > 0:
            self.eval_s_per_pair = seconds / pairs

    @property
    def rate(self) -> float:
        """Seconds per held-out pair: measured, else the plan's."""
        return self.eval_s_per_pair if math.isfinite(self.eval_s_per_pair) else self.costs.eval_s_per_pair

    @property
    def slowdown(self) -> float:
        """How much slower than :class:`Costs` this machine runs now: the measured evaluation rate
        against the plan's, else the phases measured so far (0.5..50)."""
        if math.isfinite(self.eval_s_per_pair):
            ratio = self.eval_s_per_pair / self.costs.eval_s_per_pair
        else:
            done = [p for p in self.phases if math.isfinite(p.over)]
            ratio = max((p.over for p in done), default=1.0)
        return min(max(ratio, 0.5), 50.0)

    # -------------------------------------------------------------- the final evaluation

    def final_cost_s(
        self, frames: int | None = None, kiss_icp: bool | None = None, probes: bool = True, sequences: int | None = None
    ) -> float:
        """The final evaluation at the measured speed: ``frames`` per sequence (None: whole) of
        the first ``sequences`` held-out sequences (None: all)."""
        per_seq = self.heldout_frames // max(self.sequences, 1)
        f = per_seq if frames is None else min(frames, per_seq)
        kiss = self.kiss_icp if kiss_icp is None else kiss_icp and self.kiss_icp
        n = self.sequences if sequences is None else min(sequences, self.sequences)
        # fixed_s is not scaled: measured on the busy machine already, and mostly file work (a run
        # 9.5x slower than Costs per pair spent ~10 s on it)
        return (
            self.costs.fixed_s
            + n * (f - 1) * self.rate
            + (n * f * self.costs.kiss_icp_s_per_frame * self.slowdown if kiss else 0.0)
            + (n * PROBE_PAIRS_PER_SEQUENCE * self.rate if probes else 0.0)
        )

    def final_reserve_s(self) -> float:
        """What training leaves for the final evaluation: all of it at the measured speed, but at
        most :data:`FINAL_SHARE` of the time after the world and the shards (and never less than
        the shortest final evaluation)."""
        cap = FINAL_SHARE * max(self.plan.budget_s - self.plan.world_s - self.plan.shards_s, 0.0)
        least = self.final_cost_s(MIN_FINAL_FRAMES, kiss_icp=False, probes=False, sequences=1)
        return max(min(self.final_cost_s(), cap), least)

    def final_plan(self) -> FinalPlan:
        """The fullest final evaluation that fits in the time left: all held-out sequences whole
        with KISS-ICP and the pair probes; else without KISS-ICP; else fewer whole sequences
        (t_rel needs whole ones: a shortened path may hold no 100 m segment), with the probes,
        then without; else the first frames of one sequence (at least :data:`MIN_FINAL_FRAMES`)."""
        left = self.left_s()
        per_seq = self.heldout_frames // max(self.sequences, 1)
        for kiss in (True, False) if self.kiss_icp else (False,):
            cost = self.final_cost_s(None, kiss)
            if cost <= left:
                return FinalPlan(None, kiss, True, cost)
        for probes in (True, False):
            for n in range(self.sequences - 1 if probes else self.sequences, 0, -1):
                cost = self.final_cost_s(None, False, probes, n)
                if cost <= left:
                    return FinalPlan(None, False, probes, cost, n if n < self.sequences else None)
        fixed = self.final_cost_s(1, False, False, 1) + self.rate  # all but the frames
        frames = int((left - fixed) / self.rate) + 1 if self.rate > 0 else per_seq
        frames = min(max(frames, MIN_FINAL_FRAMES), per_seq)
        frames = per_seq if frames >= 0.9 * per_seq else frames  # within 10 %: whole (the margin absorbs it)
        return FinalPlan(
            None if frames >= per_seq else frames,
            False,
            False,
            self.final_cost_s(frames, False, False, 1),
            1 if self.sequences > 1 else None,
        )

    # -------------------------------------------------------------- training and its held-out points

    def begin_training(self, train_s: float) -> None:
        self.begin("training", train_s)
        self.train_end = self.clock() + train_s

    def should_stop_training(self) -> bool:
        """True when the final evaluation (:meth:`final_reserve_s`) no longer fits after this batch."""
        return self.clock() + self.final_reserve_s() >= self.deadline

    def heldout_allowance_s(self) -> float:
        """Seconds the held-out points may still spend: :data:`HELDOUT_SHARE` of the training
        phase, less what they spent."""
        planned = self.phases[-1].planned_s if self.phases and self.phases[-1].name == "training" else self.plan.train_s
        return HELDOUT_SHARE * planned - self._heldout_spent

    def heldout_point(self, points_left: int) -> int | None:
        """Frames per sequence for the held-out point due now (one of ``points_left`` still to
        come), or None to drop it: each gets an equal part of the allowance, and every point the
        frames of the first (``point_frames``)."""
        per_seq = self.heldout_frames // max(self.sequences, 1)
        # an equal part of what the points may still spend, and never into the final evaluation's time
        share = min(self.heldout_allowance_s() / max(points_left, 1), self.left_s() - self.final_reserve_s())
        fits = int(share / (self.sequences * self.rate)) + 1 if self.rate > 0 else per_seq
        want = self.point_frames or per_seq
        if fits < min(want, MIN_POINT_FRAMES) or fits < 2:
            room = f"{share:.0f} s left for it" if share > 0 else "no time left for it before the final evaluation"
            self.adapted.append(
                f"a held-out point at {self.elapsed_s() / 60:.1f} min was dropped "
                f"({room}, {self.sequences * (want - 1) * self.rate:.0f} s needed)"
            )
            return None
        frames = min(want, fits)
        if self.point_frames is None:
            self.point_frames = frames
            if frames < per_seq:
                self.adapted.append(
                    f"held-out points during training score the first {frames} of {per_seq} frames per sequence"
                )
        return frames

    def heldout_spent(self, seconds: float) -> None:
        self._heldout_spent += seconds

    def point_too_slow(self, pairs_done: int, pairs_total: int, seconds: float, frames: int) -> bool:
        """During a point: whether its measured speed would take it past its share (after its
        first chunk); the caller stops it and the rate is kept."""
        if pairs_done <= 0 or pairs_done >= pairs_total:
            return False
        projected = seconds / pairs_done * pairs_total
        share = max(self.heldout_allowance_s() - seconds, 0.0) + seconds
        return projected > 1.5 * share

    # -------------------------------------------------------------- the end

    def report(self, margin: float | None = None) -> tuple[bool, str]:
        """(kept, text): whether the run ended within budget + margin (:func:`margin_s`) and a
        sentence; an overrun names the phases that ran over their plan and by how much."""
        margin = margin_s(self.plan.budget_s / 60) if margin is None else margin
        elapsed = self.elapsed_s()
        kept = elapsed <= self.plan.budget_s + margin
        text = (
            f"{elapsed / 60:.1f} min end to end (budget {self.plan.budget_s / 60:g} min, +{margin / 60:.1f} min margin"
        )
        if kept:
            text += ")"
        else:
            slow = [p for p in self.phases if math.isfinite(p.over) and p.over > 1.2 and p.actual_s - p.planned_s > 5]
            causes = (
                ", ".join(
                    f"{p.name} took {p.actual_s:.0f} s instead of {p.planned_s:.0f} s ({p.over:.1f}x)" for p in slow
                )
                or "every phase kept its plan, the margins did not hold"
            )
            text += (
                f": EXCEEDED by {(elapsed - self.plan.budget_s - margin) / 60:.1f} min; {causes}; the machine ran "
                f"{self.slowdown:.1f}x slower than the plan's rates (Costs, dvlo4d/demo/budget.py))"
            )
        if self.adapted:
            text += "; to keep the budget: " + "; ".join(self.adapted)
        return kept, text
