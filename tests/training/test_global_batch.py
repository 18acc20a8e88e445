"""The global batch. ``data.global_batch_size`` fixes the clips per optimizer step on
any number of ranks (per rank x world x accumulation); accumulated and DDP steps equal the step
of one big batch; every fit says its schedule; ``optim.lr_scaling`` scales the lr once.

The gradient comparisons run the network in eval mode (no dropout, no random-K grouping,
BatchNorm on its running statistics), so that a clip's loss depends on that clip alone and the
three ways of computing one step must agree to float tolerance.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from torch.distributed.algorithms.ddp_comm_hooks import default_hooks
from torch.nn.parallel import DistributedDataParallel

from dvlo4d.config import load_config
from dvlo4d.data.batch_plan import batch_plan_of, plan_batches
from dvlo4d.data.shards import plan_clips
from dvlo4d.errors import ConfigError
from dvlo4d.training.schedule import sit_out_warning, training_schedule
from dvlo4d.training.train import fit, run_dir
from tests.helpers.paths import REPO, free_port
from tests.helpers.tiny_runs import PreemptAt, RecordSteps, tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"
PAPER = REPO / "conf" / "experiment" / "kitti_paper.yaml"
SBATCH = REPO / "conf" / "slurm" / "train.sbatch"
# frames of KITTI odometry sequences 00-06 (the training split of Section IV-A)
KITTI_TRAIN_FRAMES = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761, "06": 1101}


# ----------------------------------------------------------------------------- the plan


def test_plan_splits_the_global_batch_over_ranks_and_micro_batches():
    assert plan_batches(8, None, 4).global_batch == 32  # Lightning's rule: per rank x world
    p = plan_batches(8, 8, 1)
    assert (p.per_rank, p.accumulation, p.global_batch) == (8, 1, 8)
    p = plan_batches(8, 8, 8)
    assert (p.per_rank, p.accumulation, p.rank_step_clips) == (1, 1, 1)
    p = plan_batches(2, 16, 2)  # 8 clips per rank in micro-batches of 2
    assert (p.per_rank, p.accumulation, p.global_batch) == (2, 4, 16)
    with pytest.raises(ConfigError, match=r"global_batch_size=8 .*world size 64"):
        plan_batches(8, 8, 64)
    with pytest.raises(ConfigError, match=r"not a multiple of data.batch_size=3"):
        plan_batches(3, 8, 1)


def _kitti_train_clips(clip_len: int = 60) -> int:
    return sum(len(plan_clips(n, s, clip_len, clip_len, "clips")[0]) for s, n in KITTI_TRAIN_FRAMES.items())


def _plan(cfg, world_size: int):
    return batch_plan_of(cfg.data, world_size)


def _sbatch_world() -> int:
    text = SBATCH.read_text()
    nodes = int(re.search(r"#SBATCH --nodes=(\d+)", text).group(1))
    tasks = int(re.search(r"#SBATCH --ntasks-per-node=(\d+)", text).group(1))
    return nodes * tasks


def test_paper_config_gives_620_steps_per_epoch_on_one_gpu_and_on_the_sbatch_allocation():
    cfg = load_config(PAPER)
    clips = _kitti_train_clips()
    assert clips == 251  # KITTI 00-06 in clips of T_C = 60 pairs
    world = _sbatch_world()
    assert world == 8
    for w in (1, 2, 4, world):
        s = training_schedule(cfg, _plan(cfg, w), clips)
        assert s.global_batch == 8 and s.batches_per_epoch == 31 and s.optimizer_steps_per_epoch == 620, (w, s)
        assert s.total_optimizer_steps == 620 * 300 and s.clips_sitting_out == 3
    assert training_schedule(cfg, _plan(cfg, 8), clips).per_rank_batch == 1
    # the decay of Section IV-B: x0.7 every 13 epochs, at 1e-5 from epoch 13 x 13
    assert training_schedule(cfg, _plan(cfg, 1), clips).min_lr_from_epoch == 169
    with pytest.raises(ConfigError, match="64"):
        training_schedule(cfg, _plan(cfg, 64), clips)


def test_without_a_global_batch_more_ranks_mean_fewer_steps_and_a_warning():
    cfg = load_config(PAPER, ["data.global_batch_size=null"])
    s = training_schedule(cfg, _plan(cfg, 8), _kitti_train_clips())
    assert s.global_batch == 64 and s.optimizer_steps_per_epoch == 3 * 20 and s.clips_sitting_out == 59
    message = sit_out_warning(s)
    assert message and "59 of 251" in message and "--clip-stride" in message
    assert sit_out_warning(training_schedule(load_config(PAPER), _plan(load_config(PAPER), 8), 251)) is None


@pytest.mark.parametrize("rule, factor", [("none", 1.0), ("linear", 4.0), ("sqrt", 2.0)])
def test_lr_scaling_rules(rule, factor):
    cfg = load_config(PAPER, ["data.global_batch_size=32", f"optim.lr_scaling={rule}"])
    s = training_schedule(cfg, _plan(cfg, 8), 251)
    assert s.lr == pytest.approx(1e-3 * factor) and s.min_lr == pytest.approx(1e-5 * factor)


# ----------------------------------------------------------------------------- steps on 1 and 4 ranks


class NetEval(L.Callback):
    """Per-clip computation (see the module docstring)."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        pl_module.net.eval()


class GradRecorder(L.Callback):
    """Per optimizer step of this rank: the (all-reduced) gradients of the first two steps and
    the clip keys of the step; per backward, the gradient buckets DDP all-reduced in it (a
    counting comm hook); written to ``<out>/rank<r>.pt``."""

    def __init__(self, out: str) -> None:
        self.out = out
        self.grads: list[dict[str, torch.Tensor]] = []
        self.keys: list[list[str]] = []
        self.global_steps: list[int] = []
        self.syncs: list[int] = []  # buckets all-reduced by each backward, in order
        self._reduced = 0

    def on_train_start(self, trainer, pl_module) -> None:
        if isinstance(trainer.strategy.model, DistributedDataParallel):
            trainer.strategy.model.register_comm_hook(None, self._count_allreduce)

    def _count_allreduce(self, state, bucket):
        self._reduced += 1
        return default_hooks.allreduce_hook(state, bucket)

    def on_after_backward(self, trainer, pl_module) -> None:
        self.syncs.append(self._reduced)
        self._reduced = 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.keys.append(list(batch.keys))

    def on_before_optimizer_step(self, trainer, pl_module, optimizer) -> None:
        if len(self.grads) < 2:
            self.grads.append(
                {n: p.grad.detach().clone() for n, p in pl_module.named_parameters() if p.grad is not None}
            )

    def on_train_end(self, trainer, pl_module) -> None:
        self.global_steps.append(trainer.global_step)
        torch.save(
            {"grads": self.grads, "keys": self.keys, "global_step": trainer.global_step, "syncs": self.syncs},
            Path(self.out) / f"rank{trainer.global_rank}.pt",
        )


COMMON = {
    "data.global_batch_size": 8,
    "data.augment": False,
    "trainer.max_epochs": 1,
    "trainer.check_val_every_n_epoch": 100,
    "trainer.checkpoint_every_n_steps": 0,
    "model.head_dropout": 0.0,
}


def _run(world: dict, root: Path, name: str, ranks: int, **extra) -> dict:
    out = root / f"{name}_ranks"
    out.mkdir(parents=True)
    overrides = {"run.name": name, **COMMON, **extra}
    if ranks > 1:
        overrides.update({"trainer.devices": ranks, "trainer.strategy": "ddp_spawn", "trainer.accelerator": "cpu"})
    cfg = load_config(TINY, tiny_overrides(world, root / "runs", **overrides))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DVLO4D_DDP_TIMEOUT_S", "60")
        mp.setenv("OMP_NUM_THREADS", "1")
        mp.setenv("MASTER_ADDR", "127.0.0.1")
        mp.setenv("MASTER_PORT", str(free_port()))
        trainer, _ = fit(cfg, [NetEval(), GradRecorder(str(out))])
    recs = [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(ranks)]
    return {"cfg": cfg, "trainer": trainer, "ranks": recs}


@pytest.fixture(scope="module")
def global_batch_runs(tiny_world, tmp_path_factory):
    """One epoch at global batch 8 on 12 clips (one global batch, two sub-clip steps): 1 rank x 8,
    1 rank x 4 x 2 accumulations, and 4 ranks x 1 x 2 accumulations (ddp_spawn, gloo): DDP and
    accumulation in one launch, the suite's costliest fixture kept to one spawn."""
    root = tmp_path_factory.mktemp("global_batch")
    return {
        "1x8": _run(tiny_world, root, "one", 1, **{"data.batch_size": 8}),
        "1x4x2": _run(tiny_world, root, "accum", 1, **{"data.batch_size": 4}),
        "4x1x2": _run(tiny_world, root, "ddp4accum", 4, **{"data.batch_size": 1}),
    }


@pytest.mark.slow
def test_every_plan_makes_the_same_optimizer_steps_on_the_same_clips(global_batch_runs):
    ref = global_batch_runs["1x8"]["ranks"][0]
    assert ref["global_step"] == 2 and len(ref["keys"]) == 1 and len(ref["keys"][0]) == 8
    for name, run in global_batch_runs.items():
        assert {r["global_step"] for r in run["ranks"]} == {2}, name  # one batch x two sub-clips, every rank
        per_step = [sorted(k for r in run["ranks"] for k in r["keys"][j]) for j in range(len(ref["keys"]))]
        assert per_step == [sorted(ref["keys"][0])], name  # the union of the ranks' clips = the 1-rank step's


def _max_rel_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    num = sum(float((a[k].double() - b[k].double()).norm() ** 2) for k in a) ** 0.5
    den = sum(float(a[k].double().norm() ** 2) for k in a) ** 0.5
    return num / den


@pytest.mark.slow
def test_accumulated_and_ddp_steps_equal_the_big_batch_step(global_batch_runs):
    ref = global_batch_runs["1x8"]["ranks"][0]["grads"]
    assert len(ref) == 2 and sum(float(g.abs().sum()) for g in ref[0].values()) > 0
    for name in ("1x4x2", "4x1x2"):
        for rank in global_batch_runs[name]["ranks"]:
            for step in range(2):
                assert _max_rel_diff(ref[step], rank["grads"][step]) < 1e-4, (name, step)
    # the comparison can fail: a plan that averaged over the wrong count would be off by 2x
    half = {k: v / 2 for k, v in global_batch_runs["1x4x2"]["ranks"][0]["grads"][0].items()}
    assert _max_rel_diff(ref[0], half) > 0.4


@pytest.mark.slow
def test_ddp_all_reduces_once_per_optimizer_step(global_batch_runs):
    """Accumulated micro-batches sum their gradients locally (DDP no_sync); only a step's last
    backward all-reduces, so 2 micro-batches per step cost one all-reduce, not two."""
    for rank in global_batch_runs["4x1x2"]["ranks"]:
        syncs = rank["syncs"]  # 2 optimizer steps x 2 micro-batches (DDP rebuilds its buckets after step 1)
        assert len(syncs) == 4 and syncs[0] == syncs[2] == 0 and min(syncs[1], syncs[3]) > 0, syncs
    assert global_batch_runs["1x4x2"]["ranks"][0]["syncs"] == [0, 0, 0, 0]  # no DDP, no all-reduce


@pytest.mark.slow
def test_start_block_is_said_and_stored(global_batch_runs):
    for name in ("1x8", "4x1x2"):
        cfg = global_batch_runs[name]["cfg"]
        stored = (run_dir(cfg) / "schedule.yaml").read_text()
        assert (
            "global_batch: 8" in stored
            and "optimizer_steps_per_epoch: 2" in stored
            and "clips_sitting_out: 4" in stored
        )
    assert "world_size: 4" in (run_dir(global_batch_runs["4x1x2"]["cfg"]) / "schedule.yaml").read_text()
    hparams = (
        run_dir(global_batch_runs["4x1x2"]["cfg"]) / "hparams.yaml"
    ).read_text()  # TensorBoard writes into the run directory
    assert "accumulation: 2" in hparams and "per_rank_batch: 1" in hparams


@pytest.mark.slow
def test_fit_prints_the_start_block_and_warns_about_clips_sitting_out(tiny_world, tmp_path, capfd, caplog):
    _run(tiny_world, tmp_path, "said", 1, **{"data.batch_size": 4, "trainer.limit_train_batches": 1})
    out = capfd.readouterr().out
    assert (
        "[dvlo4d] schedule: world size 1: 4 clip(s) per rank x 2 accumulation step(s) x 1 rank(s) = global batch 8"
        in out
    )
    assert "4 clip(s) (33 %) sit out every epoch" in out
    assert any("4 of 12 training clips (33 %) sit out" in r.getMessage() for r in caplog.records)


def test_lr_scaling_is_applied_once_at_set_up(tiny_world, tmp_path):
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world,
            tmp_path,
            **{
                "data.global_batch_size": 4,
                "optim.lr_scaling": "linear",
                "optim.base_batch_size": 8,
                "optim.lr": 2e-3,
                "trainer.limit_train_batches": 1,
                "trainer.check_val_every_n_epoch": 100,
            },
        ),
    )
    trainer, module = fit(cfg)
    groups = trainer.optimizers[0].param_groups
    assert groups[0]["initial_lr"] == pytest.approx(1e-3) and groups[0]["lr"] == pytest.approx(1e-3)
    assert module.lr_scale == pytest.approx(0.5)
    stored = json.loads(json.dumps(dict(trainer.loggers[0].hparams)))  # what the dashboards got
    assert stored["schedule"]["lr"] == pytest.approx(1e-3) and stored["schedule"]["lr_scaling"] == "linear"


def test_clip_stride_writes_overlapping_training_clips(tiny_world, tmp_path):
    from dvlo4d.cli import main
    from dvlo4d.data.shards import ShardSet

    out = tmp_path / "overlap"
    assert (
        main(
            [
                "shards",
                "--kitti-root",
                str(tiny_world["kitti"]),
                "--sequences",
                "00",
                "--out",
                str(out),
                "--clip-len",
                "4",
                "--clip-stride",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    starts = [c.key for c in ShardSet(out).clips]
    assert len(starts) == len(plan_clips(25, "00", 4, 2, "clips")[0]) == 11  # 6 without overlap
    assert starts[:3] == ["00_000000", "00_000002", "00_000004"]


ACCUM = {
    "data.global_batch_size": 4,
    "data.batch_size": 2,
    "trainer.max_epochs": 1,
    "trainer.deterministic": True,
    "trainer.check_val_every_n_epoch": 100,
    "trainer.checkpoint_every_n_steps": 0,
    "model.head_dropout": 0.0,
}


@pytest.fixture(scope="module")
def accumulated_runs(tiny_world, tmp_path_factory):
    """Global batch 4 as 2 micro-batches of 2 (12 clips: 3 batches, 6 steps): an uninterrupted
    epoch, and one pre-empted after its 2nd batch (its run directory copied, to resume twice)."""
    import shutil

    root = tmp_path_factory.mktemp("accumulated")
    straight, first = RecordSteps(), RecordSteps()
    fit(load_config(TINY, tiny_overrides(tiny_world, root, **{"run.name": "straight", **ACCUM})), [straight])
    fit(load_config(TINY, tiny_overrides(tiny_world, root, **{"run.name": "cut", **ACCUM})), [first, PreemptAt(2)])
    shutil.copytree(root / "cut", root / "cut_elastic")
    return {"root": root, "straight": straight, "first": first}


def _resume(world: dict, runs: dict, name: str, **extra) -> tuple[L.Trainer, RecordSteps]:
    second = RecordSteps()
    cfg = load_config(
        TINY, tiny_overrides(world, runs["root"], **{"run.name": name, "run.ckpt_path": "last", **ACCUM, **extra})
    )
    trainer, _ = fit(cfg, [second])
    return trainer, second


@pytest.mark.slow
def test_resume_is_exact_under_accumulation(tiny_world, accumulated_runs):
    runs = accumulated_runs
    straight, first = runs["straight"], runs["first"]
    assert len(straight.keys) == 3 and all(len(k) == 4 for k in straight.keys)  # 12 clips / 4
    trainer, second = _resume(tiny_world, runs, "cut")
    assert first.keys + second.keys == straight.keys and trainer.global_step == 3 * 2
    assert np.allclose(first.losses + second.losses, straight.losses, rtol=0, atol=1e-6)
    a = torch.load(runs["root"] / "straight" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    b = torch.load(runs["root"] / "cut" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    assert max((a[k].double() - b[k].double()).abs().max().item() for k in a) <= 1e-6


@pytest.mark.slow
def test_a_fixed_global_batch_resumes_elastically_on_another_split(tiny_world, accumulated_runs):
    """Pre-empted with 2 micro-batches of 2 per step, resumed with 1 of 4 (as 8 GPUs -> 4): the
    same clips per step continue; without a global batch the same change is refused."""
    from dvlo4d.training.resume import check_start, resolve_ckpt_path

    runs = accumulated_runs
    trainer, second = _resume(tiny_world, runs, "cut_elastic", **{"data.batch_size": 4})
    assert runs["first"].keys + second.keys == runs["straight"].keys and trainer.global_step == 6
    # the same steps on the same clips; BatchNorm normalises micro-batches of 4 instead of 2 now
    assert np.allclose(runs["first"].losses + second.losses, runs["straight"].losses, rtol=0.01, atol=0)

    rigid = load_config(
        TINY,
        tiny_overrides(
            tiny_world,
            runs["root"],
            **{
                "run.name": "cut",
                "run.ckpt_path": "last",
                **ACCUM,
                "data.global_batch_size": "null",
                "data.batch_size": 4,
            },
        ),
    )
    root = run_dir(rigid)
    with pytest.raises(ConfigError, match=r"data.batch_size: 2 -> 4"):
        check_start(rigid, root, resolve_ckpt_path(rigid, root))


@pytest.mark.slow
def test_dashboards_may_change_on_resume_but_the_optimisation_may_not(tiny_world, accumulated_runs):
    from dvlo4d.training.resume import check_start, resolve_ckpt_path

    runs = accumulated_runs
    extra = {"trainer.loggers": "[tensorboard,csv,mlflow]", "trainer.mlflow_experiment": "other"}
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world, runs["root"], **{"run.name": "cut_elastic", "run.ckpt_path": "last", **ACCUM, **extra}
        ),
    )
    root = run_dir(cfg)
    check_start(cfg, root, resolve_ckpt_path(cfg, root))  # no refusal
    lr = load_config(
        TINY,
        tiny_overrides(
            tiny_world, runs["root"], **{"run.name": "cut_elastic", "run.ckpt_path": "last", **ACCUM, "optim.lr": 0.5}
        ),
    )
    with pytest.raises(ConfigError, match=r"optim.lr"):
        check_start(lr, root, resolve_ckpt_path(lr, root))
