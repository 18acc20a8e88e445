"""Run dashboards (issue 29, item 4): ``trainer.loggers`` adds MLflow and W&B to TensorBoard and
CSV; every metric and the run's config reach each of them, TensorBoard names the run, and a
resumed start appends to the same run in each dashboard."""

from __future__ import annotations

import importlib.util

import pytest

from dvlo4d.config import load_config
from dvlo4d.errors import ConfigError
from dvlo4d.training.train import build_loggers, fit, run_dir
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"


@pytest.mark.slow
def test_tiny_fit_reaches_a_real_mlflow_file_store_and_a_resume_appends(
    tiny_world, tmp_path, monkeypatch, one_thread, capsys
):
    pytest.importorskip("mlflow")
    from mlflow.tracking import MlflowClient
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    store = f"file:{tmp_path / 'mlruns'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    over = tiny_overrides(
        tiny_world,
        tmp_path / "runs",
        **{"run.name": "mlf", "trainer.loggers": "[tensorboard,mlflow]", "trainer.limit_val_batches": 0},
    )
    trainer, _ = fit(load_config(TINY, over))
    root = run_dir(load_config(TINY, over))
    run_id = (root / "mlflow_run_id").read_text().strip()
    assert f"[dvlo4d] MLflow: run {run_id} of experiment 'dvlo4d' at {store}" in capsys.readouterr().out
    client = MlflowClient(tracking_uri=store)
    run = client.get_run(run_id)
    assert run.info.run_name == "mlf"
    assert client.get_experiment(run.info.experiment_id).name == "dvlo4d"
    history = client.get_metric_history(run_id, "train/loss_step")
    assert history and all(m.value == m.value for m in history)  # finite numbers, not NaN
    params = run.data.params
    assert params["config/run/name"] == "mlf" and params["config/data/clip_len"] == "4"
    assert not (root / "csv").exists()  # only the loggers asked for
    # TensorBoard: event files in the run directory, so `tensorboard --logdir <run.root>` names the run;
    # every scalar it got reached MLflow too, point for point
    events = EventAccumulator(str(root), size_guidance={"scalars": 0})
    events.Reload()
    tags = events.Tags()["scalars"]
    assert "train/loss_step" in tags and "train/lr" in tags
    for tag in tags:
        tb = [(e.step, round(e.value, 4)) for e in events.Scalars(tag)]
        ml = sorted((m.step, round(m.value, 4)) for m in client.get_metric_history(run_id, tag))
        assert ml == sorted(tb), tag
    # a resume (one more epoch) continues the same MLflow run
    first = [m.step for m in history]
    fit(load_config(TINY, [*over, "run.ckpt_path=last", "trainer.max_epochs=2"]))
    assert (root / "mlflow_run_id").read_text().strip() == run_id
    steps = [m.step for m in client.get_metric_history(run_id, "train/loss_step")]
    assert len(steps) == 2 * len(first) and min(set(steps) - set(first)) > max(first)
    assert len(client.search_runs([run.info.experiment_id])) == 1


def test_wandb_offline_gets_metrics_and_config(tiny_world, tmp_path, monkeypatch, one_thread):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    over = tiny_overrides(
        tiny_world,
        tmp_path / "runs",
        **{"run.name": "wb", "trainer.loggers": "[csv,wandb]", "trainer.limit_val_batches": 0},
    )
    fit(load_config(TINY, over))
    import wandb

    wandb.finish()  # Lightning leaves the run open until the process exits; this flushes it now
    root = run_dir(load_config(TINY, over))
    run_id = (root / "wandb_run_id").read_text().strip()
    runs = list((root / "wandb").glob(f"offline-run-*-{run_id}"))
    assert runs, sorted(p.name for p in (root / "wandb").iterdir())
    # the offline run log (protobuf records, strings stored as they are) holds the metrics and the config
    log = next(runs[0].glob("run-*.wandb")).read_bytes()
    for needle in (b"train/loss_step", b"train/lr", b"clip_len"):
        assert needle in log, needle


def test_unknown_or_missing_logger_is_a_config_error(tmp_path, monkeypatch):
    cfg = load_config(TINY, [f"run.root={tmp_path}", "trainer.loggers=[tensorboard,comet]"])
    with pytest.raises(ConfigError, match="unknown comet; choose from tensorboard, csv, mlflow, wandb"):
        build_loggers(cfg, run_dir(cfg))
    import builtins

    real_import = builtins.__import__

    def no_wandb(name, *args, **kwargs):
        if name == "wandb":
            raise ImportError("no wandb here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_wandb)
    cfg = load_config(TINY, [f"run.root={tmp_path}", "trainer.loggers=[wandb]"])
    with pytest.raises(ConfigError, match=r"pip install 'dvlo4d\[wandb\]'"):
        build_loggers(cfg, run_dir(cfg))


def test_a_database_store_without_full_mlflow_names_the_fix(tiny_world, tmp_path):
    """The mlflow extra installs mlflow-skinny, and sqlite:/// (MLflow's recommended
    store) then crashed with a 54-line traceback that never named `pip install mlflow`."""
    pytest.importorskip("mlflow")
    if importlib.util.find_spec("sqlalchemy") is not None:
        pytest.skip("the full MLflow is installed: a database store works")
    over = tiny_overrides(
        tiny_world,
        tmp_path / "runs",
        **{"trainer.loggers": "[mlflow]", "trainer.mlflow_tracking_uri": f"sqlite:///{tmp_path}/mlflow.db"},
    )
    with pytest.raises(ConfigError, match="a database store needs the full MLflow \\(pip install mlflow\\)"):
        fit(load_config(TINY, over))
