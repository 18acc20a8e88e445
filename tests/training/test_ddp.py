"""A 2-process CPU DDP fit (gloo) runs to the end without hanging, each rank sees
disjoint clips, the logged metrics are reduced across ranks, and rank 0 writes the checkpoint.

The fit runs in-process with ``trainer.strategy=ddp_spawn``: Lightning spawns two children that
unpickle the Trainer with its callbacks, so :class:`RecordRankSteps` (module level, picklable)
writes what each rank saw to ``<out>/rank<r>.json``; the parent reads them after the fit.
``DVLO4D_DDP_TIMEOUT_S`` bounds every collective, so a hang fails fast instead of blocking.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from dvlo4d.checkpoint import load_trained
from dvlo4d.config import load_config
from dvlo4d.data.datamodule import TrainClipDataset, sequence_ids
from dvlo4d.data.shards import ShardSet
from dvlo4d.training.train import csv_metrics_files, fit, run_dir
from tests.helpers.paths import REPO, free_port
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"
WORLD = 2


class RecordRankSteps(L.Callback):
    """Per training batch of this rank: the clip keys, the rank-local batch loss (the value the
    module hands to ``log_dict``) and the step value Lightning logged (reduced across ranks)."""

    def __init__(self, out: str) -> None:
        self.out = out
        self.rows: list[dict] = []
        self._local: float | None = None

    def on_train_start(self, trainer, pl_module) -> None:
        original = pl_module.log_dict

        def log_dict(metrics, *args, **kwargs):
            if "train/loss" in metrics:
                self._local = float(metrics["train/loss"])
            return original(metrics, *args, **kwargs)

        pl_module.log_dict = log_dict  # an instance attribute in this rank's process only

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        dm = trainer.datamodule
        self.rows.append(
            {
                "global_rank": trainer.global_rank,
                "world_size": trainer.world_size,
                "dm_rank": dm.rank,
                "dm_world_size": dm.world_size,
                "epoch": trainer.current_epoch,
                "batch_idx": batch_idx,
                "keys": list(batch.keys),
                "local_loss": self._local,
                "logged_step_loss": float(trainer.callback_metrics["train/loss_step"]),
                "global_step": trainer.global_step,
            }
        )
        self._local = None
        path = Path(self.out) / f"rank{trainer.global_rank}.json"
        path.write_text(json.dumps(self.rows))  # rewritten every batch: what got done before a hang shows


@pytest.fixture(scope="module")
def ddp_run(tiny_world, tmp_path_factory):
    """One 2-rank ddp_spawn fit of one epoch (validation off), shared by the tests below."""
    root = tmp_path_factory.mktemp("ddp")
    out = root / "ranks"
    out.mkdir()
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world,
            root / "runs",
            **{
                "run.name": "ddp",
                "trainer.devices": WORLD,
                "trainer.strategy": "ddp_spawn",
                "trainer.accelerator": "cpu",
                "trainer.max_epochs": 1,
                "trainer.check_val_every_n_epoch": 100,
                "trainer.checkpoint_every_n_steps": 0,
            },
        ),
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DVLO4D_DDP_TIMEOUT_S", "60")
        mp.setenv("OMP_NUM_THREADS", "1")
        mp.setenv("MASTER_ADDR", "127.0.0.1")
        mp.setenv("MASTER_PORT", str(free_port()))
        trainer, module = fit(cfg, [RecordRankSteps(str(out))])
    ranks = {}
    for r in range(WORLD):
        path = out / f"rank{r}.json"
        assert path.is_file(), f"rank {r} recorded no batch"
        ranks[r] = json.loads(path.read_text())
    return {"cfg": cfg, "trainer": trainer, "module": module, "ranks": ranks, "world": tiny_world}


@pytest.mark.slow
def test_ddp_fit_runs_to_the_end_on_both_ranks(ddp_run):
    trainer, ranks = ddp_run["trainer"], ddp_run["ranks"]
    assert trainer.state.finished and trainer.world_size == WORLD
    for r, rows in ranks.items():
        assert {(row["global_rank"], row["world_size"]) for row in rows} == {(r, WORLD)}
        # the datamodule took rank / world size from the Trainer in setup
        assert {(row["dm_rank"], row["dm_world_size"]) for row in rows} == {(r, WORLD)}
        assert [row["batch_idx"] for row in rows] == list(range(len(rows)))
        # one optimizer step per sub-clip: clip_len 4 / sub_clip_len 2 -> 2 per batch
        assert rows[-1]["global_step"] == 2 * len(rows)


def test_each_rank_sees_disjoint_clips_covering_the_epoch(ddp_run):
    cfg, ranks = ddp_run["cfg"], ddp_run["ranks"]
    shards = ShardSet(cfg.data.train_shards)
    clips = shards.clips_of(sequence_ids(cfg.data.train_sequences))
    all_keys = {c.key for c in clips}
    B = int(cfg.data.batch_size)
    n_per_rank = len(clips) // (B * WORLD)
    assert len(clips) == 12 and n_per_rank == 3  # 2 sequences x 6 clips; 12 // (2 x 2): nothing dropped
    seen = {r: [row["keys"] for row in rows] for r, rows in ranks.items()}
    for r in range(WORLD):
        assert len(seen[r]) == n_per_rank and all(len(k) == B for k in seen[r])
    flat = {r: [k for b in seen[r] for k in b] for r in seen}
    for r in range(WORLD):
        assert len(set(flat[r])) == len(flat[r])  # no clip twice within a rank
    assert not set(flat[0]) & set(flat[1])
    assert set(flat[0]) | set(flat[1]) == all_keys
    # and exactly the pure function of (seed, epoch, rank, world size)
    for r in range(WORLD):
        ds = TrainClipDataset(
            shards.read_clip,
            clips,
            transform=None,
            batch_size=B,
            sub_clip_len=2,
            seed=cfg.run.seed,
            rank=r,
            world_size=WORLD,
        )
        assert seen[r] == ds.batch_keys(0)


def _csv_rows(root: Path) -> list[dict[str, str]]:
    with open(csv_metrics_files(root)[-1]) as f:
        return list(csv.DictReader(f))


def test_logged_losses_are_reduced_across_ranks(ddp_run):
    ranks = ddp_run["ranks"]
    local = np.array([[row["local_loss"] for row in ranks[r]] for r in range(WORLD)])  # (ranks, steps)
    assert np.isfinite(local).all()
    # the ranks trained on different clips: their losses differ, so the reduction is visible
    assert np.abs(local[0] - local[1]).max() > 1e-4
    # step values (sync_dist=True): every rank logged the cross-rank mean of the step's losses
    for r in range(WORLD):
        logged = np.array([row["logged_step_loss"] for row in ranks[r]])
        assert np.allclose(logged, local.mean(axis=0), rtol=0, atol=1e-5), (r, logged, local)
    # epoch value: Lightning's batch-size-weighted mean per rank (all batches have B = 2, equal
    # step counts), then the mean over ranks = the mean of all 2 x 3 local step losses
    rows = _csv_rows(run_dir(ddp_run["cfg"]))
    epoch = [float(r["train/loss_epoch"]) for r in rows if r.get("train/loss_epoch")]
    assert len(epoch) == 1
    assert abs(epoch[0] - local.mean()) <= 1e-5, (epoch, local)
    assert min(abs(epoch[0] - local[r].mean()) for r in range(WORLD)) > 1e-5  # not one rank's own mean
    steps = [float(r["train/loss_step"]) for r in rows if r.get("train/loss_step")]
    assert np.allclose(steps, local.mean(axis=0), rtol=0, atol=1e-5)
    # the corrupt-sample count is summed over ranks (none here)
    assert [float(r["data/corrupt_samples"]) for r in rows if r.get("data/corrupt_samples")] == [0.0]


def test_rank_zero_writes_one_loadable_checkpoint(ddp_run):
    cfg, module = ddp_run["cfg"], ddp_run["module"]
    ckpt_dir = run_dir(cfg) / "checkpoints"
    assert sorted(p.name for p in ckpt_dir.iterdir()) == ["last.ckpt"]  # no temporaries, no per-rank copies
    ckpt = torch.load(ckpt_dir / "last.ckpt", weights_only=False)
    assert ckpt["global_step"] == 2 * 3 and ckpt["hyper_parameters"]["config"]["trainer"]["devices"] == WORLD
    # the weights are the trained ones (DDP kept the ranks identical; Lightning returns rank 0's)
    trained = module.state_dict()
    assert ckpt["state_dict"].keys() == trained.keys()
    assert all(torch.equal(ckpt["state_dict"][k], trained[k].cpu()) for k in trained)
    fresh = load_trained(ckpt_dir / "last.ckpt")
    assert fresh.cfg.data.clip_len == 4
    params = dict(fresh.net.named_parameters())
    assert all(torch.equal(p.cpu(), ckpt["state_dict"][f"net.{k}"]) for k, p in params.items())
    assert all(torch.isfinite(p).all() for p in params.values())
    assert any(not torch.equal(p, torch.zeros_like(p)) for p in params.values())
