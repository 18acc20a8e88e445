"""The worlds a study trains and scores on.

* ``--data demo`` (default): the demo's synthetic world (``--preset tunnel``: the same plan in
  the tunnel world, where the LiDAR cannot place the motion along the track) (:class:`dvlo4d.demo.DemoPlan`, shared
  with ``dvlo4d bench learning`` through ``--world``): training sequences 00-03, the validation
  sequences 32/33 of a world of their own seed (decisions) and the demo's held-out 20/21 (the
  reported table), each with its mean-velocity baseline from the training sequences. The base
  config goes through :func:`dvlo4d.demo.demo_config`, so any ``--config`` gets the demo's shards.
* ``--data config``: the base config's own shards (a cluster with KITTI): validation =
  ``data.val_shards`` / ``data.val_sequences``, held-out = ``data.test_shards`` /
  ``data.test_sequences`` (for kitti_paper both are 07-10, the paper's own protocol). No
  mean-velocity baseline is known there (its ratio is null).
"""

from __future__ import annotations

import math
from pathlib import Path

from dvlo4d.study.runner import World


def demo_world(
    config: str | None, world_dir: str | Path, progress: bool = True, minutes: float = 10.0, preset: str = "tiny"
) -> World:
    """The demo world (generated on first use, ~2 minutes) and its two scored sets; ``preset``
    ``tunnel``: the same plan (sequences, seeds, lengths) in the tunnel world (docs/DATA.md)."""
    from dvlo4d.benchmarks.learning import heldout_set
    from dvlo4d.demo import DEMO_CONFIG, DemoPlan, demo_config, make_shards, make_world

    # minutes: the lr anneal of the demo recipe follows the budget (dvlo4d.demo.decay_interval)
    plan = DemoPlan(Path(world_dir), minutes=minutes, seed=0, preset=preset)
    base = config or DEMO_CONFIG
    probe_cfg = demo_config(plan, progress, [], config=base)
    make_world(plan, progress)
    make_shards(plan, int(probe_cfg.data.clip_len))
    validation = heldout_set(plan, "validation", progress)
    heldout = heldout_set(plan, "demo", progress)

    def make_config(overrides: list[str]):
        return demo_config(plan, progress, overrides, config=base)

    return World(
        make_config,
        validation,
        heldout,
        {
            "data": "demo",
            "preset": preset,
            "world": str(plan.out),
            "validation": validation.sequences,
            "heldout": heldout.sequences,
            "mean_velocity_t_rel": {
                "validation": validation.mean_velocity_t_rel,
                "heldout": heldout.mean_velocity_t_rel,
            },
        },
        probe_frames=plan.probe_frames,
    )


def config_world(config: str, overrides: list[str] | None = None) -> World:
    """The base config's own validation and test shards."""
    from dvlo4d.benchmarks.learning import HeldOut
    from dvlo4d.config import load_config

    cfg = load_config(config, list(overrides or []))
    nan = math.nan
    validation = HeldOut("validation", Path(cfg.data.val_shards), [str(s) for s in cfg.data.val_sequences], nan, nan)
    heldout = HeldOut("heldout", Path(cfg.data.test_shards), [str(s) for s in cfg.data.test_sequences], nan, nan)

    def make_config(more: list[str]):
        return load_config(config, more)

    return World(
        make_config,
        validation,
        heldout,
        {
            "data": "config",
            "validation": [str(validation.shards), validation.sequences],
            "heldout": [str(heldout.shards), heldout.sequences],
        },
    )
