"""Building and running a training job: run directory, loggers, callbacks, Trainer, resume.

The run directory is ``<run.root>/<run.name>``: a pure function of the config, so DDP children
(which re-run the command line) and SLURM requeues land in the same folder, find ``last.ckpt``
and append to the same TensorBoard/CSV logs (and MLflow / W&B runs: ``trainer.loggers``). What a start may do there (resume, refuse a changed
config, refuse to overwrite) is :mod:`dvlo4d.training.resume`.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import os
import uuid
import zipfile
from datetime import timedelta
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, MLFlowLogger, TensorBoardLogger
from lightning.pytorch.plugins.environments import ClusterEnvironment, SLURMEnvironment, TorchElasticEnvironment
from lightning.pytorch.strategies import DDPStrategy

from dvlo4d.config import Config
from dvlo4d.config.checks import parse_duration
from dvlo4d.data.datamodule import ClipDataModule
from dvlo4d.errors import ConfigError, LoaderWorkerDiedError
from dvlo4d.training.callbacks import (
    AtomicCheckpointIO,
    LastCheckpoint,
    PreemptionHandler,
    loader_worker_died,
    os_error_text,
    remove_stale_temporaries,
)
from dvlo4d.training.lit import DVLO4DModule
from dvlo4d.training.resume import check_start, resolve_ckpt_path, save_start_config
from dvlo4d.training.run_lock import RunLock, holds_lock
from dvlo4d.training.schedule import ScheduleReport
from dvlo4d.training.validation_report import ValidationReport
from dvlo4d.training.warning_filters import silence_known_noise
from dvlo4d.training.watchdog import LoaderWatchdog

log = logging.getLogger(__name__)

MONITOR = "val/t_rel_mean"


def run_dir(cfg: Config) -> Path:
    return Path(cfg.run.root) / cfg.run.name


def csv_metrics_files(root: str | Path) -> list[Path]:
    """The run's CSV metrics files, one per (re)start, oldest first."""
    files = Path(root).glob("csv/version_*/metrics.csv")
    return sorted(files, key=lambda p: int(p.parent.name.split("_")[1]))


def env_int(name: str, default: int, low: int, high: int | None = None, what: str = "") -> int:
    """The integer environment variable ``name`` (``default`` when unset) within [low, high]; a
    :class:`ConfigError` naming the variable otherwise (Lightning and torch would raise a bare
    ``ValueError`` deep inside the start-up)."""
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return default
    try:
        value = int(raw)
    except ValueError:
        value = None
    if value is None or value < low or (high is not None and value > high):
        bounds = f">= {low}" if high is None else f"{low}-{high}"
        raise ConfigError(f"environment variable {name}={raw!r}: must be an integer {bounds}{what}")
    return value


def _strategy(cfg: Config) -> Any:
    if cfg.trainer.strategy in ("ddp", "ddp_spawn"):
        env_int("MASTER_PORT", 0, 1, 65535, " (the rendezvous port of rank 0)")
        # every parameter takes part in every step (masked empty memory), so no unused-parameter
        # search; buffers (BatchNorm statistics) are broadcast from rank 0 as usual
        return DDPStrategy(
            start_method="spawn" if cfg.trainer.strategy == "ddp_spawn" else "popen",
            timeout=timedelta(
                seconds=env_int("DVLO4D_DDP_TIMEOUT_S", 1800, 1, what=" (seconds a collective may wait)")
            ),
        )
    return cfg.trainer.strategy


def cluster_environment() -> ClusterEnvironment | None:
    """The SLURM environment when srun started this process, else None (Lightning then picks
    TorchElastic for torchrun or its own environment for ``MASTER_ADDR``/``NODE_RANK``/
    ``WORLD_SIZE``). torchrun inside an allocation (``srun torchrun ...``) is TorchElastic's: there
    ``SLURM_PROCID`` numbers the torchrun agents, not the ranks. ``auto_requeue=False``: our
    :class:`PreemptionHandler` saves and requeues."""
    if SLURMEnvironment.detect() and not TorchElasticEnvironment.detect():
        return SLURMEnvironment(auto_requeue=False)
    return None


def import_callbacks(paths: list[str]) -> list[L.Callback]:
    """``trainer.callbacks``: instances of ``package.module:Class`` (no-argument constructors)."""
    out: list[L.Callback] = []
    for path in paths:
        module_name, _, name = path.partition(":")
        if not module_name or not name:
            raise ConfigError(f"trainer.callbacks: '{path}' is not of the form package.module:Class")
        try:
            cls = getattr(importlib.import_module(module_name), name)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"trainer.callbacks: cannot import '{path}' ({exc})") from None
        if not (isinstance(cls, type) and issubclass(cls, L.Callback)):
            raise ConfigError(f"trainer.callbacks: '{path}' is not a lightning Callback class")
        out.append(cls())
    return out


LOGGERS = ("tensorboard", "csv", "mlflow", "wandb")
DATABASE_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql")  # MLflow stores that need SQLAlchemy (full mlflow)
RUN_ID_FILES = {"mlflow": "mlflow_run_id", "wandb": "wandb_run_id"}  # in the run directory


def tensorboard_logger(root: str | Path) -> TensorBoardLogger:
    """The run's TensorBoard writer: event files in the run directory itself, so that
    ``tensorboard --logdir <run.root>`` lists every run under its name (and each start appends
    to the same run)."""
    root = Path(root)
    return TensorBoardLogger(save_dir=str(root.parent), name=root.name, version="", default_hp_metric=False)


def _saved_run_id(root: Path, kind: str) -> str | None:
    path = root / RUN_ID_FILES[kind]
    return path.read_text().strip() or None if path.is_file() else None


class _CSVLogger(CSVLogger):
    """Lightning's CSV logger whose failed writes (a full or read-only disk under the logs) are a
    warning, not the end of a run whose checkpoints still save: the writer keeps the rows it could
    not write and tries them again at its next save."""

    _warned = False

    def save(self) -> None:
        try:
            super().save()
        except OSError as exc:
            if not self._warned:
                self._warned = True
                log.warning(
                    "metrics not written to %s: %s; training goes on (the checkpoints hold the run), the rows "
                    "are kept for the next write",
                    self.experiment.metrics_file_path,
                    os_error_text(exc),
                )


class _MLFlowLogger(MLFlowLogger):
    """Lightning's MLflow logger that may continue a run: MLflow refuses to change a logged
    parameter, and a resumed start logs its (slightly different) config again, so parameters the
    run already holds are left as they are."""

    def log_hyperparams(self, params: Any) -> None:
        from lightning.fabric.utilities.logger import _convert_params, _flatten_dict

        flat = _flatten_dict(_convert_params(params))
        if self._run_id is not None:
            try:
                known = set(self.experiment.get_run(self.run_id).data.params)
            except Exception:  # noqa: BLE001 - a fresh run or an unreachable server: log everything
                known = set()
            flat = {k: v for k, v in flat.items() if k not in known}
        if flat:
            super().log_hyperparams(flat)


def build_loggers(cfg: Config, root: Path) -> list[Any]:
    """``trainer.loggers``: Lightning's loggers by name. TensorBoard and MLflow / W&B runs carry on
    across (re)starts (the MLflow and W&B run ids are kept in the run directory); Lightning's CSV
    writer deletes an existing metrics.csv, so every (re)start writes csv/version_N/metrics.csv."""
    t = cfg.trainer
    names = list(t.loggers)
    unknown = [n for n in names if n not in LOGGERS]
    if unknown:
        raise ConfigError(f"trainer.loggers: unknown {', '.join(map(str, unknown))}; choose from {', '.join(LOGGERS)}")
    loggers: list[Any] = []
    for name in dict.fromkeys(names):
        if name == "tensorboard":
            loggers.append(tensorboard_logger(root))
        elif name == "csv":
            loggers.append(_CSVLogger(save_dir=str(root), name="csv"))
        elif name == "mlflow":
            try:
                import mlflow  # noqa: F401
            except ImportError:
                raise ConfigError(
                    "trainer.loggers: mlflow needs the MLflow client: pip install 'dvlo4d[mlflow]'"
                ) from None
            uri = (
                t.mlflow_tracking_uri
                or os.environ.get("MLFLOW_TRACKING_URI")
                or f"file:{Path(cfg.run.root).resolve() / 'mlruns'}"
            )
            if uri.startswith("file:") or "://" not in uri:
                # a local file store was asked for; recent MLflow refuses it unless told
                os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
            scheme = uri.split(":", 1)[0].split("+", 1)[0]
            if scheme in DATABASE_SCHEMES and importlib.util.find_spec("sqlalchemy") is None:
                raise ConfigError(
                    f"trainer.mlflow_tracking_uri={uri}: a database store needs the full MLflow (pip install mlflow); "
                    f"the client installed here (mlflow-skinny, the dvlo4d[mlflow] extra) reads file stores "
                    f"(file:/path, the default <run.root>/mlruns) and tracking servers (http://host:5000)"
                )
            loggers.append(
                _MLFlowLogger(
                    experiment_name=t.mlflow_experiment,
                    run_name=cfg.run.name,
                    tracking_uri=uri,
                    run_id=_saved_run_id(root, "mlflow"),
                )
            )
        elif name == "wandb":
            try:
                import wandb  # noqa: F401
            except ImportError:
                raise ConfigError("trainer.loggers: wandb needs the W&B client: pip install 'dvlo4d[wandb]'") from None
            from lightning.pytorch.loggers import WandbLogger

            run_id = _saved_run_id(root, "wandb") or uuid.uuid4().hex[:12]
            root.mkdir(parents=True, exist_ok=True)
            loggers.append(
                WandbLogger(project=t.wandb_project, name=cfg.run.name, save_dir=str(root), id=run_id, resume="allow")
            )
    return loggers


class RememberRunIds(L.Callback):
    """Writes the MLflow / W&B run id into the run directory at the first start (global rank 0),
    so a resume continues the same run in those dashboards."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        for logger in trainer.loggers:
            kind = (
                "mlflow"
                if isinstance(logger, MLFlowLogger)
                else "wandb"
                if type(logger).__name__ == "WandbLogger"
                else None
            )
            if kind is None:
                continue
            run_id = logger.run_id if kind == "mlflow" else logger.version
            if kind == "mlflow":  # where the dashboard is: the store and the run to open there
                name, uri = getattr(logger, "_experiment_name", logger.name), getattr(logger, "_tracking_uri", "?")
                print(f"[dvlo4d] MLflow: run {run_id} of experiment {name!r} at {uri}", flush=True)
            if (self.root / RUN_ID_FILES[kind]).is_file():
                continue
            if run_id:
                self.root.mkdir(parents=True, exist_ok=True)
                (self.root / RUN_ID_FILES[kind]).write_text(f"{run_id}\n")


def build_trainer(cfg: Config, extra_callbacks: list[L.Callback] | None = None) -> L.Trainer:
    """A Trainer with the project's loggers, checkpoints and pre-emption handling."""
    silence_known_noise()
    root = run_dir(cfg)
    ckpt_dir = root / "checkpoints"
    t = cfg.trainer
    last = LastCheckpoint(
        ckpt_dir,
        every_n_steps=t.checkpoint_every_n_steps,
        every_n_batches=t.checkpoint_every_n_batches,
        max_failed_periodic=t.max_failed_periodic_saves,
        max_failed_final=t.max_failed_final_saves,
    )
    # after a signal, a loader stuck in a fetch for trainer.signal_grace_s ends the process (exit 75)
    watchdog = LoaderWatchdog(t.signal_grace_s, last.path)
    callbacks: list[L.Callback] = [
        ModelCheckpoint(
            dirpath=ckpt_dir,
            monitor=MONITOR,
            mode="min",
            save_top_k=t.save_top_k,
            filename="epoch{epoch:03d}-trel{val/t_rel_mean:.3f}",
            auto_insert_metric_name=False,
            save_last=False,
        ),
        last,
        # trainer.max_time is handled here, not by Lightning's Timer: it stops inside the epoch
        # (an exact resume) and is one start's budget (Lightning's carries over across resumes)
        PreemptionHandler(last, max_time=parse_duration(t.max_time), clock=t.max_time_clock, watchdog=watchdog),
        ScheduleReport(root),
        ValidationReport(),  # the console line and the trajectory images of each validation
    ]
    if t.early_stopping_patience > 0:
        # check_finite=False: validation sequences shorter than 100 m have no KITTI segment and a
        # NaN t_rel, which must not end the run
        callbacks.append(
            EarlyStopping(monitor=MONITOR, mode="min", patience=t.early_stopping_patience, check_finite=False)
        )
    callbacks.extend(import_callbacks(list(t.callbacks)))
    from dvlo4d.training.runtime_callbacks import runtime_callbacks  # CPU thread rule, plain-text progress lines

    callbacks.extend(runtime_callbacks(cfg))
    callbacks.extend(extra_callbacks or [])
    plugins: list[Any] = [AtomicCheckpointIO()]
    environment = cluster_environment()
    if environment is not None:
        plugins.append(environment)
    loggers = build_loggers(cfg, root)
    callbacks.append(RememberRunIds(root))
    callbacks.append(watchdog)  # last: a batch end counts as waiting only after the others' work (saves)
    return L.Trainer(
        default_root_dir=str(root),
        max_epochs=t.max_epochs,
        enable_progress_bar=t.enable_progress_bar,
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=_strategy(cfg),
        precision=t.precision,
        deterministic=t.deterministic,
        log_every_n_steps=t.log_every_n_steps,
        check_val_every_n_epoch=t.check_val_every_n_epoch,
        limit_train_batches=t.limit_train_batches,
        limit_val_batches=t.limit_val_batches,
        num_sanity_val_steps=0,
        logger=loggers,
        callbacks=callbacks,
        plugins=plugins,
        use_distributed_sampler=False,  # the ClipDataModule splits clips by rank itself
        enable_model_summary=False,
    )


def fit(cfg: Config, extra_callbacks: list[L.Callback] | None = None) -> tuple[L.Trainer, DVLO4DModule]:
    """Train per ``cfg`` holding the run directory's lock (rank 0; :mod:`dvlo4d.training.run_lock`).
    A stop for a network failure raises its :class:`~dvlo4d.errors.RemoteUnavailableError`
    (exit status 75) after ``last.ckpt`` is saved."""
    with RunLock(run_dir(cfg), enabled=holds_lock()):
        trainer, module = _fit(cfg, extra_callbacks)
    next(c for c in trainer.callbacks if isinstance(c, PreemptionHandler)).raise_stop_error()
    return trainer, module


def _fit(cfg: Config, extra_callbacks: list[L.Callback] | None = None) -> tuple[L.Trainer, DVLO4DModule]:
    """Train per ``cfg``; resumes when ``run.ckpt_path`` says so."""
    L.seed_everything(cfg.run.seed, workers=True)
    if cfg.trainer.cpu_threads > 0:
        # many small ops: extra threads only add synchronisation (tiny CPU runs get ~10x faster)
        torch.set_num_threads(cfg.trainer.cpu_threads)
    root = run_dir(cfg)
    ckpt_path = resolve_ckpt_path(cfg, root)
    check_start(cfg, root, ckpt_path)
    trainer = build_trainer(cfg, extra_callbacks)
    if trainer.is_global_zero:
        for stale in remove_stale_temporaries(root / "checkpoints"):
            log.warning("removed %s, left by an interrupted checkpoint write", stale)
        save_start_config(cfg, root)
    module = DVLO4DModule(cfg)
    datamodule = ClipDataModule(cfg.data, seed=cfg.run.seed, num_cameras=cfg.model.num_cameras)
    handler = next(c for c in trainer.callbacks if isinstance(c, PreemptionHandler))
    start_step = _checkpoint_step(ckpt_path, cfg)
    with handler.installed():
        try:
            trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=not cfg.run.trust_checkpoint)
        except RuntimeError as exc:
            if loader_worker_died(exc):
                saved = next(c for c in trainer.callbacks if isinstance(c, LastCheckpoint)).frozen
                raise LoaderWorkerDiedError(
                    f"{exc} (the kernel's out-of-memory killer sends SIGKILL: each worker holds ~4 GB at paper "
                    f"size, docs/TRAINING.md). "
                    + (
                        f"{root / 'checkpoints' / 'last.ckpt'} is saved at step {trainer.global_step}; "
                        if saved
                        else ""
                    )
                    + "resume with run.ckpt_path=last and fewer data.num_workers (or more memory)"
                ) from None
            if ckpt_path is None or not str(exc).startswith("Error(s) in loading state_dict"):
                raise
            # a resume with run.allow_config_change=true that changed the network's sizes or parts
            lines = [line.strip() for line in str(exc).splitlines()[1:] if line.strip()]
            raise ConfigError(
                f"resuming {ckpt_path}: its network does not fit this config's ({'; '.join(lines[:2])}"
                f"{'; ...' if len(lines) > 2 else ''}). A resume cannot change the network's sizes or parts, "
                f"not even with run.allow_config_change=true: put the model keys back, or train a new run "
                f"(another run.name)"
            ) from None
    if (
        start_step is not None
        and trainer.global_step == start_step
        and handler.reason is None
        and trainer.is_global_zero
    ):
        # a resume of a run that had reached its end: Lightning returns at once, without a word
        log.warning(
            "nothing to train: %s is at epoch %d (step %d) and trainer.max_epochs=%d is reached. To train on, "
            "resume with a larger trainer.max_epochs (e.g. trainer.max_epochs=%d run.ckpt_path=last)",
            ckpt_path,
            trainer.current_epoch,
            start_step,
            cfg.trainer.max_epochs,
            2 * cfg.trainer.max_epochs,
        )
    return trainer, module


def _checkpoint_step(ckpt_path: str | None, cfg: Config) -> int | None:
    """The optimizer step a resume starts from (None for a fresh start)."""
    if ckpt_path is None:
        return None
    from dvlo4d.checkpoint import load_checkpoint

    path = Path(ckpt_path)
    ckpt = load_checkpoint(
        path, "run.trust_checkpoint=true", bool(cfg.run.trust_checkpoint), mmap=zipfile.is_zipfile(path)
    )
    return int(ckpt.get("global_step", 0))
