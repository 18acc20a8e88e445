"""The typed configuration: one dataclass schema, YAML files and ``key=value`` overrides.

Composition order (later wins): the schema's defaults, the YAML chain of the experiment file
(a file may name a parent with ``extends: other.yaml``, relative to itself), then dotted
overrides from the command line. The experiment file is a path or the name of a config that ships
with the package (``demo``, ``tiny``, ``kitti_paper``, ``argoverse``, ``ablation/no_tiu``;
:func:`resolve_config`), so the commands work from any folder of a plain (non-editable) install. An unknown key or a value of the wrong type raises
:class:`dvlo4d.errors.ConfigError` naming the key.

Each section's schema lives beside the code it configures (``dvlo4d/data/config.py``,
``dvlo4d/model/config.py``); this module composes them with the training sections.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dvlo4d.config.checks import check_values
from dvlo4d.data.config import DataConfig
from dvlo4d.errors import ConfigError
from dvlo4d.model.config import ModelConfig


# one line per field, not formatted: its trailing comment is its docs/CONFIG.md entry (dvlo4d.config.reference)
# fmt: off
@dataclass
class LossConfig:
    """Collective Average Loss (Eq. 8-10)."""

    # alpha per level, coarsest (l3) to finest (l0). The paper prints 1.6, 0.8, 0.4, 0.8; every
    # IRMVLab code base (EfficientLO-Net, PWCLO-Net, DVLO) uses 0.2 for the finest level, so the
    # paper's last value is probably a typo. We keep the paper's value (docs/PAPER_DIFFERENCES.md).
    alpha: list[float] = field(default_factory=lambda: [1.6, 0.8, 0.4, 0.8])  # alpha^l of Eq. 10, coarsest (l3) to finest (l0); paper values
    beta: float = 0.8  # weight of the refined (TIU update) loss L_re, Eq. 9
    k_t_init: float = 0.0  # learnable translation weight of Eq. 8
    k_q_init: float = -2.5  # learnable rotation weight of Eq. 8


@dataclass
class OptimConfig:
    """Adam with the paper's step decay (Section IV-B)."""

    lr: float = 1e-3  # initial learning rate (Section IV-B)
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])  # Adam beta1, beta2 (Section IV-B)
    eps: float = 1e-8  # Adam epsilon
    weight_decay: float = 1e-4  # EfficientLO-Net/DVLO code; the paper is silent
    decay_every_epochs: int = 13  # the lr decays every this many epochs (Section IV-B)
    decay_factor: float = 0.7  # EfficientLO-Net StepLR gamma; the paper says "exponential decay"
    min_lr: float = 1e-5  # the decay stops at this lr (Section IV-B)
    grad_clip_norm: float = 0.0  # 0 disables clipping
    offset_lr_mult: float = 0.1  # SQF sampling-offset layers (Deformable DETR lr_linear_proj_mult)
    sub_clips_per_step: int = 1  # one optimizer step per this many sub-clips (their CAL averaged); 1 = the paper, >1 holds steps equal across T_s (Table VIII)
    lr_scaling: str = "none"  # none, linear or sqrt: lr x (global batch / base_batch_size)^(1 or 1/2), applied once at set-up (min_lr scales with it)
    base_batch_size: int = 8  # the global batch that optim.lr belongs to (the paper's batch 8, Section IV-B)
    memory_warmup_epochs: int = 0  # first epochs train with empty MFB/MPB at every pair (TIU sees no history); 0 = off, as the paper


@dataclass
class TrainerConfig:
    """What is passed to ``lightning.Trainer`` (plus a few run-level knobs)."""

    max_epochs: int = 300  # training epochs (Section IV-B)
    accelerator: str = "auto"  # cpu, gpu, auto
    devices: Any = "auto"  # devices per node (int, list or "auto")
    num_nodes: int = 1  # nodes (SLURM: --nodes)
    strategy: str = "auto"  # auto, ddp, ddp_spawn
    precision: str = "32-true"  # 32-true, bf16-mixed, 16-mixed (pose solver, SE(3) composition, warp and losses stay float32)
    sync_batchnorm: bool = False  # BatchNorm statistics over the batch of all ranks (DDP); for small per-rank batches
    deterministic: bool = False  # torch deterministic algorithms (exact reproducibility)
    log_every_n_steps: int = 10  # logging interval in optimizer steps (one per sub-clip)
    check_val_every_n_epoch: int = 1  # validation interval in epochs
    limit_train_batches: Any = 1.0  # fraction (float) or number (int) of train batches per epoch
    limit_val_batches: Any = 1.0  # fraction or number of validation chunks
    checkpoint_every_n_steps: int = 500  # write last.ckpt at the first batch end at or past every this many optimizer steps (one per sub-clip group; 0: off)
    checkpoint_every_n_batches: int = 0  # write last.ckpt every this many training batches (clips), the meaning checkpoint_every_n_steps had before (0: off); epoch ends always save
    max_failed_periodic_saves: int = 3  # the run stops (exit 74) when this many checkpoint writes in a row failed, at a periodic save (every n steps, epoch ends)
    max_failed_final_saves: int = 1  # the same for the saves that end a start: the final one, on a signal, max_time or a data stop
    save_top_k: int = 3  # keep the k best checkpoints by val/t_rel_mean
    early_stopping_patience: int = 0  # epochs without val/t_rel_mean improvement; 0 disables
    max_nonfinite_steps: int = 100  # stop after this many skipped NaN/Inf steps; 0 = never stop
    max_time: str | None = None  # wall-clock budget of one start, "DD:HH:MM:SS" from the first batch (stops inside the epoch, last.ckpt written; a resume gets a new budget)
    max_time_clock: str = "wall"  # what trainer.max_time counts: "wall" (elapsed time) or "process" (CPU time of the training process, its threads included: a budget of compute that other jobs on a shared machine do not eat; loader workers, data.num_workers > 0, are not counted)
    signal_grace_s: float = 60.0  # after a pre-emption signal, the longest wait for the data loader's next batch; past it the run exits 75 (requeue) with the last saved checkpoint (a stalled shard server must not make a job deaf to SIGTERM); 0: wait forever
    enable_progress_bar: bool = True  # Lightning's progress bar
    cpu_threads: int = 0  # torch intra-op threads on a CPU (0: the rule of dvlo4d/runtime/threads.py from the model's input size, the batch and the cores free; tiny models get 1)
    callbacks: list[str] = field(default_factory=list)  # extra Lightning callbacks on every rank, as "package.module:Class" (constructed without arguments)
    loggers: list[str] = field(default_factory=lambda: ["tensorboard", "csv"])  # run dashboards, any of tensorboard, csv, mlflow (pip install 'dvlo4d[mlflow]'), wandb ('dvlo4d[wandb]'; WANDB_MODE=offline works without a network); docs/DASHBOARDS.md
    mlflow_tracking_uri: str | None = None  # MLflow tracking URI (null: $MLFLOW_TRACKING_URI, else file:<run.root>/mlruns, a local file store)
    mlflow_experiment: str = "dvlo4d"  # MLflow experiment the runs are filed under (each run is named run.name)
    wandb_project: str = "dvlo4d"  # Weights & Biases project (each run is named run.name)


@dataclass
class RunConfig:
    name: str = "dvlo4d"  # run name: the run directory is <root>/<name>
    root: str = "runs"  # folder of all run directories
    seed: int = 42  # seed of data order, augmentation and model randomness
    ckpt_path: str | None = None  # "last" resumes runs/<name>/checkpoints/last.ckpt
    allow_config_change: bool = False  # resume even if the config differs from the checkpoint's in keys the exact resume depends on
    trust_checkpoint: bool = False  # resume from a checkpoint that needs full unpickling (it can run code from the file); only for files you trust


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
# fmt: on


# The experiment configs and the SLURM template ship inside the package (package data); a clone
# has a ``conf`` symlink at its root pointing here, so ``conf/experiment/X.yaml`` paths work too.
CONF_DIR = Path(__file__).resolve().parent.parent / "conf"  # dvlo4d/conf, package data
EXPERIMENT_DIR = CONF_DIR / "experiment"
SBATCH_TEMPLATE = CONF_DIR / "slurm" / "train.sbatch"


def packaged_configs() -> dict[str, Path]:
    """``{name: file}`` of the experiment configs shipped with the package: the path below
    ``conf/experiment`` without ``.yaml`` (``tiny``, ``ablation/no_tiu``), and an ablation's bare
    file name as well (``no_tiu``) when no other config has it."""
    found = {
        p.relative_to(EXPERIMENT_DIR).with_suffix("").as_posix(): p for p in sorted(EXPERIMENT_DIR.rglob("*.yaml"))
    }
    stems: dict[str, list[Path]] = {}
    for p in found.values():
        stems.setdefault(p.stem, []).append(p)
    out = dict(found)
    for stem, paths in stems.items():
        if stem not in out and len(paths) == 1:
            out[stem] = paths[0]
    return out


def resolve_config(spec: str | os.PathLike) -> Path:
    """The experiment file that ``--config spec`` means: an existing file as given; else a
    packaged config by name (``demo``, ``kitti_paper.yaml``, ``ablation/no_tiu``); else a path
    that names a packaged file below some ``conf/`` folder (``conf/experiment/tiny.yaml`` run
    outside a clone) is that packaged file. Anything else is a :class:`ConfigError` that lists
    the names."""
    path = Path(spec)
    if path.is_file():
        return path
    configs = packaged_configs()
    text = str(spec)
    name = text[:-5] if text.endswith(".yaml") else text[:-4] if text.endswith(".yml") else text
    if name in configs:
        return configs[name]
    parts = path.parts
    if "conf" in parts:
        tail = parts[len(parts) - 1 - parts[::-1].index("conf") + 1 :]
        candidate = CONF_DIR.joinpath(*tail) if tail else None
        if candidate is not None and candidate.is_file():
            return candidate
    names = sorted({p.relative_to(EXPERIMENT_DIR).with_suffix("").as_posix() for p in configs.values()})
    raise ConfigError(
        f"{spec}: config file not found, and no packaged config has this name; give a "
        f"YAML path or one of: {', '.join(n for n in names if '/' not in n)} (ablations: "
        f"ablation/<name>; dvlo4d config --list)"
    )


def _yaml_chain(path: Path, seen: tuple[Path, ...] = ()) -> list[DictConfig]:
    """The YAML of ``path`` after those it ``extends`` (parents first)."""
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: 'extends' cycle through {', '.join(map(str, seen))}")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        node = OmegaConf.load(path)
    except Exception as exc:  # yaml errors come in several types
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    parent = node.pop("extends", None)
    if parent and not (path.parent / parent).is_file():
        # a copy of a packaged config outside the package: its parent is the packaged one of that name
        try:
            parent_path = resolve_config(parent)
        except ConfigError:
            raise ConfigError(f"{path}: extends {parent}, which is neither beside it nor a packaged config") from None
    else:
        parent_path = path.parent / parent if parent else None
    chain = _yaml_chain(parent_path, (*seen, path)) if parent_path is not None else []
    return [*chain, node]


def _merge(base: DictConfig, other: Any, source: str) -> DictConfig:
    try:
        return OmegaConf.merge(base, other)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or _misplaced_section(base, other) or ""
        reason = str(getattr(exc, "msg", None) or exc or type(exc).__name__).splitlines()[0]
        if not getattr(exc, "full_key", None) and key:
            reason = f"must be a section (key: value lines), got {type(_plain(other)[key]).__name__}"
        raise ConfigError(f"{source}: bad config key '{key}': {reason}") from None


def _plain(node: Any) -> Any:
    return OmegaConf.to_container(node) if isinstance(node, (DictConfig, ListConfig)) else node


def _misplaced_section(base: DictConfig, other: Any) -> str | None:
    """The top-level key of ``other`` that holds a value where the schema has a section
    (``run: [1, 2]``), which OmegaConf reports without naming the key."""
    plain = _plain(other)
    if not isinstance(plain, dict):
        return None
    return next((k for k, v in plain.items() if isinstance(base.get(k), DictConfig) and not isinstance(v, dict)), None)


# The network re-projects warped points onto the grid the data code projected the scan to, so
# its vertical FOV is the data's: data.fov_* is the one source, model.fov_* follows it (the model
# keeps its copy so that a network built from a checkpoint's model section alone is complete).
FOV_KEYS = ("fov_up_deg", "fov_down_deg")


def _tie_fov(cfg: DictConfig, explicit: DictConfig | None, source: str) -> None:
    """Copy ``data.fov_*`` into ``model.fov_*``; a ``model.fov_*`` set explicitly (in ``explicit``,
    the user's YAML and overrides, or a stored config) must equal the data's value."""
    for key in FOV_KEYS:
        data_value, model_value = float(cfg.data[key]), float(cfg.model[key])
        is_set = explicit is not None and OmegaConf.select(explicit, f"model.{key}") is not None
        if is_set and model_value != data_value:
            raise ConfigError(
                f"{source}: model.{key}={model_value} disagrees with data.{key}={data_value}; the network "
                f"re-projects onto the data grid's FOV, so set data.{key} only (model.{key} follows it)"
            )
        cfg.model[key] = data_value


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> Config:
    """Compose the schema, the YAML chain of ``path`` (a file or a packaged config's name,
    :func:`resolve_config`) and ``key=value`` overrides; ``model.fov_*`` follows ``data.fov_*``
    (:func:`_tie_fov`). Returns the typed :class:`Config`, validated once (:func:`_typed`)."""
    cfg = OmegaConf.structured(Config)
    explicit: list[DictConfig] = []
    if path is not None:
        for node in _yaml_chain(resolve_config(path)):
            cfg = _merge(cfg, node, str(path))
            explicit.append(node)
    if overrides:
        bad = [o for o in overrides if "=" not in o]
        if bad:
            raise ConfigError(f"overrides must be key=value, got {bad}")
        dotlist = OmegaConf.from_dotlist(list(overrides))
        cfg = _merge(cfg, dotlist, "command line")
        explicit.append(dotlist)
    try:
        OmegaConf.resolve(cfg)
    except OmegaConfBaseException as exc:  # ${oc.env:UNSET}, ${missing.key}
        key = getattr(exc, "full_key", None) or "?"
        reason = str(getattr(exc, "msg", None) or exc).splitlines()[0]
        raise ConfigError(f"{path or 'command line'}: cannot resolve config key '{key}': {reason}") from None
    _tie_fov(cfg, OmegaConf.merge(*explicit) if explicit else None, str(path or "command line"))
    return _typed(cfg)


def _typed(cfg: DictConfig) -> Config:
    """The composed ``cfg`` as the typed :class:`Config` (``OmegaConf.to_object``), after the
    value checks of :func:`~dvlo4d.config.checks.check_values`, whose validated model section it
    holds: every section is read at use as a typed attribute, and nothing checks it again."""
    model = check_values(cfg)
    typed = OmegaConf.to_object(cfg)
    typed.model = model
    return typed


def is_composed(cfg: Any) -> bool:
    """``cfg`` came out of :func:`load_config` or :func:`from_dict` (typed and validated)."""
    return isinstance(cfg, Config) and isinstance(cfg.model, ModelConfig) and cfg.model.validated


def to_dict(cfg: Config) -> dict[str, Any]:
    """A plain dict of the typed config (for checkpoints and ``save_hyperparameters``)."""
    return dataclasses.asdict(cfg)


def replaced(cfg: Config, **sections: dict[str, Any]) -> Config:
    """A copy of ``cfg`` with keys of whole sections replaced, e.g. ``replaced(cfg, trainer={"max_time":
    None})``: for values a command sets itself after the user's config was checked (a time budget)."""
    return dataclasses.replace(
        cfg, **{name: dataclasses.replace(getattr(cfg, name), **values) for name, values in sections.items()}
    )


def legacy_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """A stored full config whose ``model`` section lacks a later-added key gets the behaviour it
    was trained with (:func:`dvlo4d.model.config.with_legacy_defaults`, the one place that
    :class:`~dvlo4d.model.network.DVLO4D` also reads), not the schema's new default."""
    from dvlo4d.model.config import LEGACY_MODEL_VALUES, with_legacy_defaults

    model = config.get("model")
    if not isinstance(model, dict) or all(k in model for k in LEGACY_MODEL_VALUES):
        return config
    return {**config, "model": with_legacy_defaults(model)}


def from_dict(d: dict[str, Any]) -> Config:
    """Re-validate a plain dict (a checkpoint's, a stored run's) against the schema and the value
    checks of :func:`load_config`, the model keys it predates filled in with the values it was
    trained with (:func:`legacy_defaults`)."""
    d = legacy_defaults(d)
    cfg = _merge(OmegaConf.structured(Config), d, "checkpoint config")
    _tie_fov(cfg, OmegaConf.create(d), "checkpoint config")
    return _typed(cfg)


def to_yaml(cfg: Config) -> str:
    """The config as YAML, every key."""
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    """Write the config as YAML (atomically)."""
    from dvlo4d.runtime.files import write_text

    write_text(path, to_yaml(cfg))
