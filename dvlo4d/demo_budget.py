"""The demo's time budget: what ``--minutes`` has to pay for, planned before anything runs.

``dvlo4d demo --minutes M`` ends within ``M`` minutes plus :func:`margin_s` (the larger of 1 minute
and 10 %), or refuses at once, saying what it cannot fit. The parts (seconds):

    world (first run only) + shards (first run only) + training + final evaluation

The training phase gets what is left; it holds the held-out evaluation points (charged to it) and
is enforced by Lightning's ``max_time`` between batches. The final evaluation (the network, KISS-ICP,
the pair probes, plots) is reserved from :class:`Costs`, rates measured on the project's 2-core
machine while other jobs ran (a quiet machine is faster, so they err on the safe side).
"""
from __future__ import annotations

from dataclasses import dataclass

from dvlo4d.errors import ConfigError

MIN_TRAIN_S = 30.0  # below this the run trains a handful of steps: refused (Lightning's max_time floor too)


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
        parts = [f"world {self.world_s:.0f} s" if self.world_s else "world reused",
                 f"shards {self.shards_s:.0f} s" if self.shards_s else "shards reused",
                 f"training {self.train_s:.0f} s", f"final evaluation {self.final_s:.0f} s"]
        return (f"budget {self.budget_s / 60:g} min (ends within +{margin_s(self.budget_s / 60) / 60:.1f} min): "
                + ", ".join(parts))


def final_eval_s(heldout_pairs: int, heldout_frames: int, kiss_icp: bool, costs: Costs = Costs()) -> float:
    """Reserve for the final evaluation: the network over the held-out pairs, KISS-ICP over their
    frames when it runs, and :attr:`Costs.fixed_s`."""
    return (costs.fixed_s + heldout_pairs * costs.eval_s_per_pair
            + (heldout_frames * costs.kiss_icp_s_per_frame if kiss_icp else 0.0))


def plan_budget(minutes: float, world_frames_todo: int, shard_frames_todo: int, heldout_pairs: int,
                heldout_frames: int, kiss_icp: bool, costs: Costs = Costs()) -> BudgetPlan:
    """The plan of a run of ``minutes`` that still has to generate ``world_frames_todo`` frames
    and shard ``shard_frames_todo``; :class:`BudgetError` (saying what does not fit and the
    smallest budget that would) when less than :data:`MIN_TRAIN_S` would be left to train."""
    budget = minutes * 60.0
    world = world_frames_todo * costs.world_s_per_frame
    shards = shard_frames_todo * costs.shards_s_per_frame
    final = final_eval_s(heldout_pairs, heldout_frames, kiss_icp, costs)
    plan = BudgetPlan(budget, world, shards, final, budget - world - shards - final,
                      heldout_pairs * costs.eval_s_per_pair)
    if plan.train_s < MIN_TRAIN_S:
        need = (world + shards + final + MIN_TRAIN_S) / 60.0
        again = (final + MIN_TRAIN_S) / 60.0
        raise BudgetError(
            f"--minutes {minutes:g} cannot fit the demo: "
            + (f"the synthetic world ({world_frames_todo} frames) takes ~{world:.0f} s, " if world else "")
            + (f"its shards ~{shards:.0f} s, " if shards else "")
            + f"the final evaluation ~{final:.0f} s, and training needs at least {MIN_TRAIN_S:.0f} s: "
            f"use --minutes {_ceil_half(need):g} or more"
            + (f" (later runs reuse the world: --minutes {_ceil_half(again):g} fits them)" if world or shards else ""))
    return plan


def check_left(minutes: float, elapsed_s: float, final_s: float) -> float:
    """Training seconds left after the world and the shards took ``elapsed_s``; :class:`BudgetError`
    when they took so long that less than :data:`MIN_TRAIN_S` is left (what they wrote is kept)."""
    left = minutes * 60.0 - elapsed_s - final_s
    if left < MIN_TRAIN_S:
        raise BudgetError(
            f"--minutes {minutes:g}: the world and the shards took {elapsed_s:.0f} s (more than planned: a busy "
            f"machine?), leaving {max(left, 0):.0f} s to train after the final evaluation's ~{final_s:.0f} s. "
            f"They are kept; run again (they are reused) or give more --minutes")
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
