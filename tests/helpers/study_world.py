"""A study world on the tiny world: validation and held-out both its sequence 08."""

from __future__ import annotations

from pathlib import Path

from dvlo4d.benchmarks.learning import HeldOut
from dvlo4d.config import load_config
from dvlo4d.study.runner import World
from tests.helpers.tiny_runs import TINY, tiny_overrides


def tiny_study_world(world: dict[str, Path], tmp: Path) -> World:
    # validation and held-out: the tiny world's sequence 08 (the study scores both sets)
    val = HeldOut("validation", world["val"], ["08"], mean_velocity_t_rel=50.0, zero_motion_t_rel=80.0)
    held = HeldOut("heldout", world["val"], ["08"], mean_velocity_t_rel=50.0, zero_motion_t_rel=80.0)
    base = tiny_overrides(
        world, tmp, **{"trainer.max_epochs": 50, "trainer.checkpoint_every_n_steps": 0, "trainer.loggers": "[csv]"}
    )
    return World(lambda overrides: load_config(TINY, base + overrides), val, held, {"data": "tiny"}, probe_frames=5)
