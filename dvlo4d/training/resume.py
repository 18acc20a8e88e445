"""What a start of ``dvlo4d fit`` may do with the run directory it lands in.

* :func:`resolve_ckpt_path`: ``run.ckpt_path`` (None, ``last`` or a path) to the checkpoint to
  resume. A truncated, empty or unreadable ``last.ckpt`` is named in a warning and the newest
  good checkpoint of the run is taken instead; an explicit path that does not load is an error.
  A checkpoint that would run code when loaded is refused unless ``run.trust_checkpoint=true``
  (:mod:`dvlo4d.checkpoint`).
* :func:`check_start`: a start without a checkpoint to resume refuses a run directory that already
  holds a run's results (checkpoints or metrics), so a forgotten ``run.ckpt_path=last`` never
  overwrites ``last.ckpt`` nor mixes two runs' curves; a resume refuses a configuration that
  differs from the checkpoint's in any key outside :data:`SAFE_TO_CHANGE` (the exact resume
  depends on them: a new ``data.batch_size`` would drop the epoch's remaining clips), unless
  ``run.allow_config_change=true``.
* :func:`save_start_config`: ``config.yaml`` is the latest start's config, ``configs/start-NNN.yaml``
  keeps every start's.

Every rank runs these checks itself before the Trainer starts (all ranks see the same files, so
they reach the same verdict and exit together instead of waiting for each other).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from dvlo4d.checkpoint import checkpoint_problem, load_checkpoint, require_checkpoint
from dvlo4d.config import Config, from_dict, save_config, to_dict
from dvlo4d.errors import ConfigError, DataFormatError

log = logging.getLogger(__name__)

# Keys a resume may change without run.allow_config_change: where the run is, how long it
# goes on, how often it logs/checkpoints/validates, loader tuning, and the guards. Everything
# else shapes the data order, the optimisation or the network.
SAFE_TO_CHANGE = (
    "run.ckpt_path",
    "run.allow_config_change",
    "run.trust_checkpoint",
    "run.root",
    "run.name",
    "trainer.max_epochs",
    "trainer.max_time",
    "trainer.max_time_clock",
    "trainer.signal_grace_s",
    "trainer.enable_progress_bar",
    "trainer.log_every_n_steps",
    "trainer.checkpoint_every_n_steps",
    "trainer.checkpoint_every_n_batches",
    "trainer.save_top_k",
    "trainer.early_stopping_patience",
    "trainer.max_nonfinite_steps",
    "trainer.cpu_threads",
    "trainer.check_val_every_n_epoch",
    "trainer.limit_val_batches",
    "trainer.max_failed_periodic_saves",
    "trainer.max_failed_final_saves",
    "data.num_workers",
    "data.prefetch_factor",
    "data.corrupt_warn_interval_s",
    "data.max_corrupt_fraction",
    "data.val_shards",
    "data.val_sequences",
    "data.test_shards",
    "data.test_sequences",
    "data.remote_retry_window_s",
    # where the metrics go does not change what is trained
    "trainer.loggers",
    "trainer.mlflow_tracking_uri",
    "trainer.mlflow_experiment",
    "trainer.wandb_project",
)

# With a fixed data.global_batch_size the clips of every optimizer step do not depend on how the
# ranks and micro-batches split them (dvlo4d/data/batch_plan.py), and the loader position counts
# global steps: a resume may change the number of GPUs and the micro-batch (an elastic resume:
# pre-empted on 8 GPUs, continued on 4). Only BatchNorm's per-rank statistics and the per-rank
# dropout draws change.
ELASTIC_KEYS = ("trainer.devices", "trainer.num_nodes", "trainer.strategy", "trainer.sync_batchnorm", "data.batch_size")


def resume_safe_keys(stored: dict[str, Any], new: dict[str, Any]) -> tuple[str, ...]:
    """:data:`SAFE_TO_CHANGE`, plus :data:`ELASTIC_KEYS` when both configs fix the same global batch."""
    old_global = (stored.get("data") or {}).get("global_batch_size")
    if old_global is not None and old_global == (new.get("data") or {}).get("global_batch_size"):
        return (*SAFE_TO_CHANGE, *ELASTIC_KEYS)
    return SAFE_TO_CHANGE


# the opt-in a refused resume checkpoint names (dvlo4d/checkpoint.py)
TRUST_KEY = "run.trust_checkpoint=true"


def checkpoint_config(path: str | Path, trust: bool = False) -> dict[str, Any]:
    """The resolved config stored in a checkpoint written by ``dvlo4d fit`` (``trust``:
    ``run.trust_checkpoint``, see :mod:`dvlo4d.checkpoint`)."""
    ckpt = load_checkpoint(path, TRUST_KEY, trust, mmap=True)
    config = ckpt.get("hyper_parameters", {}).get("config")
    if not isinstance(config, dict):
        raise DataFormatError(path, "checkpoint holds no dvlo4d config (hyper_parameters.config)")
    return config


def resolve_ckpt_path(cfg: Config, run_root: Path) -> str | None:
    """``run.ckpt_path``: None (fresh), ``last`` (this run's last.ckpt, or the newest good
    checkpoint if it is damaged; None if the run has no checkpoint yet), or a path."""
    ckpt, trust = cfg.run.ckpt_path, bool(cfg.run.trust_checkpoint)
    if ckpt in (None, "", "none"):
        return None
    if ckpt != "last":
        return str(require_checkpoint(Path(ckpt), TRUST_KEY, trust, "run.ckpt_path: "))
    folder = run_root / "checkpoints"
    last = folder / "last.ckpt"
    candidates = sorted(folder.glob("*.ckpt"), key=lambda p: (p != last, -p.stat().st_mtime))
    if not candidates:
        log.warning("run.ckpt_path=last but %s does not exist yet: starting fresh", last)
        return None
    problems = []
    for path in candidates:
        problem = checkpoint_problem(path, TRUST_KEY, trust)
        if problem is None:
            if problems:
                log.warning("%s; resuming from the newest good checkpoint %s instead", "; ".join(problems), path)
            return str(path)
        problems.append(f"{path}: {problem}")
    raise DataFormatError(folder, "no checkpoint of this run loads: " + "; ".join(problems))


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(old: dict[str, Any], new: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{dotted key: (old value, new value)}`` of every key that differs; both configs are
    completed with the schema's defaults first (a key added since the checkpoint is no change
    unless set), model keys of old checkpoints with their legacy behaviour."""
    a, b = _flat(to_dict(from_dict(old))), _flat(new)
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def previous_results(run_root: Path) -> list[Path]:
    """Checkpoints and metrics files of earlier starts (TensorBoard event files do not count:
    Lightning creates one before training begins)."""
    return sorted([*(run_root / "checkpoints").glob("*.ckpt"), *run_root.glob("csv/version_*/metrics.csv")])


def check_start(cfg: Config, run_root: Path, ckpt_path: str | None) -> None:
    """Refuse a fresh start over an earlier run's results, and a resume with a changed config
    (see the module docstring). Raises :class:`ConfigError`."""
    if ckpt_path is None:
        found = previous_results(run_root)
        if found:
            hint = (
                "run.ckpt_path=last found no loadable checkpoint"
                if cfg.run.ckpt_path == "last"
                else "resume it with run.ckpt_path=last"
            )
            raise ConfigError(
                f"{run_root} already holds a run ({', '.join(str(p.relative_to(run_root)) for p in found[:3])}"
                f"{', ...' if len(found) > 3 else ''}); {hint}, or choose another run.name, or delete "
                f"the folder: a fresh start would overwrite last.ckpt and mix the curves"
            )
        return
    stored = checkpoint_config(ckpt_path, bool(cfg.run.trust_checkpoint))
    new = to_dict(cfg)
    safe = resume_safe_keys(stored, new)
    changes = {k: v for k, v in config_changes(stored, new).items() if k not in safe}
    if not changes:
        return
    listing = "; ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in changes.items())
    if cfg.run.allow_config_change:
        log.warning("resuming %s with a changed config (run.allow_config_change=true): %s", ckpt_path, listing)
        return
    raise ConfigError(
        f"resuming {ckpt_path} with a config that differs from the checkpoint's in {len(changes)} "
        f"key(s): {listing}. The exact resume depends on them; put them back, or pass "
        f"run.allow_config_change=true to resume anyway"
    )


def save_start_config(cfg: Config, run_root: Path) -> Path:
    """Write ``config.yaml`` (the latest start) and ``configs/start-NNN.yaml`` (this start's,
    numbered from 0); returns the latter."""
    history = run_root / "configs"
    history.mkdir(parents=True, exist_ok=True)
    n = len(list(history.glob("start-*.yaml")))
    path = history / f"start-{n:03d}.yaml"
    save_config(cfg, path)
    save_config(cfg, run_root / "config.yaml")
    return path
