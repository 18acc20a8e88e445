"""Value checks of a composed config: the schema checks types, these check ranges.

``check_values(cfg)`` runs inside :func:`dvlo4d.config.load_config`, so ``dvlo4d config``,
``fit`` and every other command refuse e.g. ``data.batch_size=-3`` or ``data.sub_clip_len=0``
with a :class:`dvlo4d.errors.ConfigError` naming the key, before any work starts. Besides the
per-key :data:`RULES` it checks what ``fit`` would otherwise refuse later: the names Lightning
accepts (``trainer.precision``, ``trainer.devices``, ``trainer.accelerator``), the model section
as the network reads it (:meth:`dvlo4d.model.config.ModelConfig.validate`, the one place that
checks ``model.*`` keys: ranges, names such as ``model.fusion``, per-level list lengths), and keys that must agree (``data.sub_clip_len <=
data.clip_len``, ``loss.alpha`` per level, ``data.cache_mb``'s needs, ``pipe:`` sources only
with ``data.allow_pipe``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import timedelta
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from dvlo4d.errors import ConfigError
from dvlo4d.model.config import ModelConfig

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
    return (
        lambda v: (isinstance(v, int) and v >= 0) or (isinstance(v, float) and 0.0 <= v <= 1.0)
    ), "must be a number of batches (int >= 0) or a fraction in [0, 1] (float)"


def _inside_run_root() -> Rule:
    """``run.name``: a folder under ``run.root`` (sub-folders allowed), never a path out of it."""

    def ok(v: Any) -> bool:
        parts = str(v).replace("\\", "/").split("/")
        return bool(str(v).strip()) and not str(v).startswith("/") and all(p not in ("..", "") for p in parts)

    return ok, "must be a folder name under run.root (no '..', no absolute path, no empty part)"


def _one_of(*values: Any) -> Rule:
    return (lambda v: v in values), f"must be one of {', '.join(map(str, values))}"


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _devices_ok(v: Any) -> bool:
    """Lightning's ``devices``: a count >= 1, -1 (all), "auto", or a non-empty list of distinct
    device indices (also as a string: "2", "-1", "0,1")."""
    if isinstance(v, str) and v != "auto":
        parts = [p.strip() for p in v.strip().strip(",").split(",")]
        if not all(p.lstrip("-").isdigit() for p in parts):
            return False
        v = int(parts[0]) if len(parts) == 1 else [int(p) for p in parts]
    if _is_int(v):
        return v >= 1 or v == -1
    if isinstance(v, list):
        return bool(v) and all(_is_int(i) and i >= 0 for i in v) and len(set(v)) == len(v)
    return v == "auto"


def _devices() -> Rule:
    return _devices_ok, 'must be a device count >= 1, -1 (all), "auto" or a non-empty list of device indices'


def _all(ok: Callable[[Any], bool], what: str) -> Rule:
    """A list whose every entry (of nested lists too) passes ``ok``."""

    def each(v: Any) -> bool:
        return all(each(x) for x in v) if isinstance(v, list) else ok(v)

    return (lambda v: isinstance(v, list) and each(v)), f"must be a list of {what}"


# trainer.precision: every setting Lightning 2.x accepts, less Transformer Engine's (needs its own package)
PRECISIONS = ("32-true", "32", "16-mixed", "16", "bf16-mixed", "bf16", "16-true", "bf16-true", "64-true", "64")
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps", "tpu")
AUG_PER = ("frame", "clip")  # data.aug_per: the modes of dvlo4d.data.transforms.ClipTransform.augmentations
MAX_TIME_CLOCKS = (
    "wall",
    "process",
)  # trainer.max_time_clock: the clocks of dvlo4d.training.callbacks.PreemptionHandler
LR_SCALINGS = ("none", "linear", "sqrt")  # dvlo4d.training.schedule.LR_SCALINGS
SPLITS = ("train", "val", "test")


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
    "data.aug_per": _one_of(*AUG_PER),
    "data.cache_mb": _at_least(0),
    "data.shuffle_buffer": _at_least(0),
    "data.remote_retries": _at_least(0),
    "data.remote_timeout_s": _positive(),
    "data.remote_min_bytes_per_s": _at_least(0),
    "data.global_batch_size": _at_least(1),  # null: batch_size x devices x nodes (skipped)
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
    "optim.sub_clips_per_step": _at_least(1),
    "optim.lr_scaling": _one_of(*LR_SCALINGS),
    "optim.base_batch_size": _at_least(1),
    "loss.alpha": _all(lambda a: a >= 0, "weights >= 0"),
    "trainer.max_epochs": _at_least(1),
    "trainer.num_nodes": _at_least(1),
    "trainer.strategy": _one_of("auto", "ddp", "ddp_spawn"),
    "trainer.precision": _one_of(*PRECISIONS),
    "trainer.accelerator": _one_of(*ACCELERATORS),
    "trainer.devices": _devices(),
    "trainer.log_every_n_steps": _at_least(1),
    "trainer.check_val_every_n_epoch": _at_least(1),
    "trainer.limit_train_batches": _limit_batches(),
    "trainer.limit_val_batches": _limit_batches(),
    "trainer.checkpoint_every_n_steps": _at_least(0),
    "trainer.checkpoint_every_n_batches": _at_least(0),
    "trainer.save_top_k": _at_least(-1),
    "trainer.early_stopping_patience": _at_least(0),
    "trainer.max_nonfinite_steps": _at_least(0),
    "trainer.max_time": _duration_or_none(),
    "trainer.max_time_clock": _one_of(*MAX_TIME_CLOCKS),
    "trainer.cpu_threads": _at_least(0),
    "trainer.signal_grace_s": _at_least(0),
    "run.name": _inside_run_root(),
}


def _lookup(cfg: DictConfig, key: str) -> Any:
    """The value at ``key`` (None if absent), lists as plain lists."""
    value = OmegaConf.select(cfg, key, default=None)
    return OmegaConf.to_container(value) if isinstance(value, (ListConfig, DictConfig)) else value


def _agreement_problems(cfg: DictConfig) -> list[str]:
    """Keys that are each in range but disagree with each other (``fit`` would refuse them)."""
    problems = []
    clip_len, sub = _lookup(cfg, "data.clip_len"), _lookup(cfg, "data.sub_clip_len")
    if _is_int(clip_len) and _is_int(sub) and sub > clip_len:
        problems.append(
            f"data.sub_clip_len={sub} must be <= data.clip_len={clip_len} (a sub-clip is cut from one clip)"
        )
    alpha, strides = _lookup(cfg, "loss.alpha"), _lookup(cfg, "model.strides")
    if isinstance(alpha, list) and isinstance(strides, list) and len(alpha) != len(strides):
        problems.append(
            f"loss.alpha has {len(alpha)} weights, the model {len(strides)} pose levels "
            f"(model.strides); one weight per level, coarsest first"
        )
    if (_lookup(cfg, "data.cache_mb") or 0) > 0:
        for key, needed in (("data.augment", False), ("data.lidar_noise_sigma", 0), ("data.num_workers", 0)):
            if _lookup(cfg, key) != needed:
                problems.append(
                    f"data.cache_mb > 0 needs {key}={str(needed).lower()} (cached clips must be the "
                    f"same every epoch and live in the training process), got {_lookup(cfg, key)!r}"
                )
    if not _lookup(cfg, "data.allow_pipe"):
        for split in SPLITS:
            spec = _lookup(cfg, f"data.{split}_shards")
            if isinstance(spec, str) and spec.startswith("pipe:"):
                problems.append(
                    f"data.{split}_shards={spec!r} is a pipe: command, run by the shell; set "
                    f"data.allow_pipe=true to allow it (only for a config you trust)"
                )
    return problems


def _model_section(cfg: DictConfig) -> tuple[ModelConfig | None, list[str]]:
    """The typed ``model`` section, validated by the network's own checks
    (:meth:`ModelConfig.validate`), or what they refuse in it."""
    try:
        model = ModelConfig.from_any(_lookup(cfg, "model"))
    except (ValueError, TypeError) as exc:
        return None, [str(exc) if str(exc).startswith("model.") else f"model: {exc}"]
    return model, []


def check_values(cfg: DictConfig) -> ModelConfig:
    """Raise :class:`ConfigError` naming every key whose value is out of range, and every
    disagreement of :func:`_agreement_problems` and :func:`_model_section`; else return the
    typed, validated ``model`` section (the only validation it gets: the network takes it as is)."""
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
    problems += _agreement_problems(cfg)
    model = None
    if not any(p.startswith("model.") for p in problems):  # the network's checks assume sane shapes
        model, more = _model_section(cfg)
        problems += more
    if problems or model is None:
        raise ConfigError("bad config value(s): " + "; ".join(problems))
    return model
