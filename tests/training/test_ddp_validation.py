"""DDP validation on any rank count. With more ranks than validation sequences a rank
has no sequence; Lightning refused its empty loader ("ClipLoader within local rank has zero
length") and the job died at its first validation. Now such a rank runs one padding batch, every
rank reaches the epoch-end gather, and the metric equals the single-process one.

3 gloo ranks with 2 sequences (``ddp_spawn``, validation on: two ranks own a sequence each, the
third runs the padding batch), then the same checkpoint validated in one process. (A 2-rank, one-
sequence launch tested the same path again at ~20 s of the suite; the split itself is tested for
every rank count in tests/data/test_datamodule.py.)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import lightning as L
import pytest
import torch

from dvlo4d.config import load_config
from dvlo4d.data.clip_batch import PaddingBatch
from dvlo4d.data.datamodule import ClipDataModule
from dvlo4d.data.shards import WriteConfig, write_shards
from dvlo4d.training.lit import DVLO4DModule
from dvlo4d.training.train import fit, run_dir
from tests.helpers.paths import REPO, free_port
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"


class RecordValidation(L.Callback):
    """Per rank: the validation batches it ran (padding or a sequence) and the metrics it logged."""

    def __init__(self, out: str) -> None:
        self.out = out
        self.batches: list[str] = []

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self.batches.append("padding" if isinstance(batch, PaddingBatch) else batch.sequence[0])

    def on_validation_end(self, trainer, pl_module) -> None:
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        path = Path(self.out) / f"rank{trainer.global_rank}.json"
        path.write_text(json.dumps({"batches": self.batches, "metrics": metrics}))


@pytest.fixture(scope="module")
def two_sequence_val(tiny_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("val2") / "shards"
    write_shards(
        WriteConfig(root=str(tiny_world["kitti"]), sequences=["00", "08"], out=str(out), clip_len=4, kind="sequences"),
        progress=False,
    )
    return out


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


@pytest.mark.slow
@pytest.mark.timeout(900)  # 3 interpreters on a shared 2-core machine can take minutes to start
@pytest.mark.parametrize("world,sequences", [(3, ["00", "08"])])
def test_ddp_validation_with_more_ranks_than_sequences_equals_the_single_process_metric(
    tiny_world, two_sequence_val, tmp_path, monkeypatch, world, sequences
):
    val = tiny_world["val"] if sequences == ["08"] else two_sequence_val
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world,
            tmp_path / "runs",
            **{
                "run.name": f"val{world}",
                "trainer.devices": world,
                "trainer.strategy": "ddp_spawn",
                "trainer.accelerator": "cpu",
                "trainer.limit_train_batches": 1,
                "trainer.checkpoint_every_n_steps": 0,
                "data.val_shards": val,
                "data.val_sequences": f"[{','.join(sequences)}]",
            },
        ),
    )
    out = tmp_path / "ranks"
    out.mkdir()
    monkeypatch.setenv("DVLO4D_DDP_TIMEOUT_S", "300")  # a loaded 2-core machine is slow
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", str(free_port()))
    trainer, _ = fit(cfg, [RecordValidation(str(out))])
    assert trainer.state.finished
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(world)]
    # whole sequences per rank; the ranks beyond the sequence count ran one padding batch
    owners = [sorted(set(r["batches"]) - {"padding"}) for r in ranks]
    assert sorted(s for o in owners for s in o) == sorted(sequences)
    assert [r["batches"] for r in ranks[len(sequences) :]] == [["padding"]] * (world - len(sequences))

    # the same weights validated in one process
    module = DVLO4DModule.load_from_checkpoint(
        str(run_dir(cfg) / "checkpoints" / "last.ckpt"), map_location="cpu", weights_only=True
    )
    dm = ClipDataModule(cfg.data, seed=cfg.run.seed, num_cameras=cfg.model.num_cameras)
    single = L.Trainer(
        accelerator="cpu", devices=1, logger=False, enable_progress_bar=False, enable_model_summary=False
    ).validate(module, datamodule=dm, verbose=False)[0]
    single = {k: v for k, v in single.items() if k.startswith("val/")}  # ("step" is logged beside them)
    keys = {f"val/{m}/{s}" for m in ("rpe_t", "rpe_r", "t_rel", "r_rel") for s in sequences}
    assert keys <= set(single) and single[f"val/rpe_t/{sequences[0]}"] > 0
    for r in ranks:
        assert set(r["metrics"]) == set(single)
        bad = {k: (r["metrics"][k], single[k]) for k in single if not _same(r["metrics"][k], float(single[k]))}
        assert not bad, bad


def test_an_idle_ranks_metric_state_stays_float64_after_moving_to_a_device():
    """The cause of the DDP crash once the empty loader was fixed: torchmetrics resets the dtype
    on ``.to(device)``, the idle rank's empty state became float32 and the gather mismatched."""
    from dvlo4d.evaluation.validation_metric import OdometryMetric

    assert OdometryMetric().to("cpu").dtype == torch.float64
