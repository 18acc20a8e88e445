"""Value checks of a composed config: the schema checks types, these check ranges.

``check_values(cfg)`` runs inside :func:`dvlo4d.config.load_config`, so ``dvlo4d config``,
``fit`` and every other command refuse e.g. ``data.batch_size=-3`` or ``data.sub_clip_len=0``
with a :class:`dvlo4d.errors.ConfigError` naming the key, before any work starts.
"""
from __future__ import annotations

import math
from datetime import timedelta
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from dvlo4d.errors import ConfigError

Rule = tuple[Callable[[Any], bool], str]


def _at_least(n: float) -> Rule:
    return (lambda v: v >= n), f"must be >= {n:g}"


def _positive() -> Rule:
    return (lambda v: v > 0), "must be > 0"


def _fraction(open_low: bool = False) -> Rule:
    if open_low:
        return (lambda v: 0 < v <= 1), "must be in (0, 1]"
    return (lambda v: 0 <= v <= 1), "must be in [0, 1]"


def parse_duration(text: str | None) -> timedelta | None:
    """``"DD:HH:MM:SS"`` (Lightning's ``max_time`` string; ``"HH:MM:SS"`` also accepted) to a
    timedelta; None or "" is no limit. Raises ValueError on anything else."""
    if text in (None, ""):
        return None
    parts = str(text).split(":")
    if len(parts) not in (3, 4) or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"expected DD:HH:MM:SS, got {text!r}")
    d, h, m, sec = [0] * (4 - len(parts)) + [int(p) for p in parts]
    return timedelta(days=d, hours=h, minutes=m, seconds=sec)


def _duration_or_none() -> Rule:
    def ok(v: Any) -> bool:
        try:
            parse_duration(v)
        except ValueError:
            return False
        return True

    return ok, 'must be "DD:HH:MM:SS" (or "HH:MM:SS"), or null for no limit'


def _limit_batches() -> Rule:
    return (lambda v: (isinstance(v, int) and v >= 0) or (isinstance(v, float) and 0.0 <= v <= 1.0)), \
        "must be a number of batches (int >= 0) or a fraction in [0, 1] (float)"


def _one_of(*values: Any) -> Rule:
    return (lambda v: v in values), f"must be one of {', '.join(map(str, values))}"


RULES: dict[str, Rule] = {
    "data.clip_len": _at_least(1),
    "data.sub_clip_len": _at_least(1),
    "data.batch_size": _at_least(1),
    "data.num_workers": _at_least(0),
    "data.prefetch_factor": _at_least(1),
    "data.grid_h": _at_least(1),
    "data.grid_w": _at_least(1),
    "data.image_h": _at_least(1),
    "data.image_w": _at_least(1),
    "data.image_scale": _positive(),
    "data.crop_radius": _positive(),
    "data.frame_step": _at_least(1),
    "data.lidar_noise_sigma": _at_least(0),
    "data.aug_prob": _fraction(),
    "data.reverse_prob": _fraction(),
    "data.corrupt_warn_interval_s": _at_least(0),
    "data.max_corrupt_fraction": _fraction(),
    "loss.beta": _at_least(0),
    "optim.lr": _positive(),
    "optim.eps": _positive(),
    "optim.weight_decay": _at_least(0),
    "optim.decay_every_epochs": _at_least(1),
    "optim.decay_factor": _fraction(open_low=True),
    "optim.min_lr": _at_least(0),
    "optim.grad_clip_norm": _at_least(0),
    "optim.offset_lr_mult": _at_least(0),
    "optim.memory_warmup_epochs": _at_least(0),
    "trainer.max_epochs": _at_least(1),
    "trainer.num_nodes": _at_least(1),
    "trainer.strategy": _one_of("auto", "ddp", "ddp_spawn"),
    "trainer.log_every_n_steps": _at_least(1),
    "trainer.check_val_every_n_epoch": _at_least(1),
    "trainer.limit_train_batches": _limit_batches(),
    "trainer.limit_val_batches": _limit_batches(),
    "trainer.checkpoint_every_n_steps": _at_least(0),
    "trainer.save_top_k": _at_least(-1),
    "trainer.early_stopping_patience": _at_least(0),
    "trainer.max_nonfinite_steps": _at_least(0),
    "trainer.max_time": _duration_or_none(),
    "trainer.cpu_threads": _at_least(0),
    "model.num_cameras": _at_least(1),
    "model.history_len": _at_least(1),
    "model.head_dropout": ((lambda v: 0 <= v < 1), "must be in [0, 1)"),
}


def _lookup(cfg: DictConfig, key: str) -> Any:
    return OmegaConf.select(cfg, key, default=None)


def check_values(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` naming every key whose value is out of range."""
    problems = []
    for key, (ok, what) in RULES.items():
        value = _lookup(cfg, key)
        if key != "trainer.max_time" and value is None:
            continue  # a key another section's schema does not have (yet)
        if isinstance(value, float) and not math.isfinite(value):
            problems.append(f"{key}={value} must be finite")
            continue
        try:
            good = ok(value)
        except TypeError:  # e.g. a list where a number belongs (Any-typed keys)
            good = False
        if not good:
            problems.append(f"{key}={value!r} {what}")
    betas = _lookup(cfg, "optim.betas")
    if betas is not None and (len(betas) != 2 or not all(0 <= b < 1 for b in betas)):
        problems.append(f"optim.betas={list(betas)} must be two values in [0, 1)")
    if problems:
        raise ConfigError("bad config value(s): " + "; ".join(problems))
