"""Training: dvlo4d fit end to end, exact resume, memory reset/detach, NaN guard, checkpoints."""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from dvlo4d.config import load_config, to_dict
from dvlo4d.data.datamodule import ClipDataModule
from dvlo4d.model.network import DVLO4D
from dvlo4d.model.predict import encode_frame
from dvlo4d.training.callbacks import AtomicCheckpointIO
from dvlo4d.training.lit import DVLO4DModule
from dvlo4d.training.train import csv_metrics_files, fit, run_dir
from tests.helpers.tiny_runs import TINY, PreemptAt, RecordSteps, first_clip, tiny_overrides, train_on


def read_csv_metrics(root: Path) -> list[dict[str, str]]:
    with open(csv_metrics_files(root)[-1]) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_fit_tiny_logs_and_checkpoints(tiny_world, tmp_path, capsys):
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **{"run.name": "smoke"}))
    rec = RecordSteps()
    trainer, _ = fit(cfg, [rec])
    root = run_dir(cfg)
    assert (root / "checkpoints" / "last.ckpt").is_file()
    assert any(root.glob("events.out.tfevents.*"))  # TensorBoard names the run after run.name
    assert (root / "config.yaml").is_file() and load_config(root / "config.yaml").data.clip_len == 4
    rows = read_csv_metrics(root)
    logged = {k for r in rows for k, v in r.items() if v}
    for key in (
        "train/loss_step",
        "train/loss_l0_step",
        "train/loss_l3_step",
        "train/loss_refined_step",
        "train/k_t_step",
        "train/k_q_step",
        "train/grad_norm_step",
        "train/lr",
        "train/pairs_per_s",
        "val/t_rel_mean",
        "val/rpe_t/08",
        "data/corrupt_samples",
    ):
        assert key in logged, key
    # 2 sequences x 6 clips of 4 pairs, batch 2 -> 6 batches of 2 sub-clips: 12 optimizer steps
    assert len(rec.keys) == 6 and trainer.global_step == 12
    # one console line per validation with the mean t_rel (the held-out 08 is < 100 m: n/a -> nan)
    # and the per-pair RPE that is logged
    said = [line for line in capsys.readouterr().out.splitlines() if line.startswith("validation at step")]
    assert len(said) == 1
    m = re.fullmatch(
        r"validation at step 12 \(batch 6, epoch 0\): mean t_rel nan % \(08: nan\), mean r_rel nan deg/100 m "
        r"\(no 100 m segment\); RPE per pair (\d+\.\d{3}) m, (\d+\.\d{3}) deg",
        said[0],
    )
    assert m, said[0]
    val = next(r for r in rows if r.get("val/rpe_t_mean"))
    assert m.groups() == (f"{float(val['val/rpe_t_mean']):.3f}", f"{float(val['val/rpe_r_mean']):.3f}")
    ckpt = torch.load(root / "checkpoints" / "last.ckpt", weights_only=False)
    assert ckpt["hyper_parameters"]["config"]["data"]["clip_len"] == 4  # a plain dict


@pytest.mark.slow
def test_training_loss_falls_and_the_model_tells_motions_apart(tiny_world, tmp_path):
    """Overfit on the training clips of two sequences (no augmentation). The loss must fall, and
    the trained model must tell the pairs' different motions apart: its forward translations
    follow the truth across the 48 training pairs. A fit of the output biases alone (one constant
    pose, which also lowers the loss) has no spread and no correlation, and fails."""
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world,
            tmp_path,
            **{
                "run.name": "overfit",
                "trainer.max_epochs": 24,
                "trainer.limit_train_batches": 1,
                "trainer.check_val_every_n_epoch": 100,
                "data.augment": False,
                "optim.lr": 3e-3,
            },
        ),
    )
    rec = RecordSteps()
    _, module = fit(cfg, [rec])
    first, last = np.mean(rec.losses[:2]), np.mean(rec.losses[-2:])
    assert last < first - 0.5, (first, last, rec.losses)
    dm = ClipDataModule(cfg.data, seed=cfg.run.seed, rank=0, world_size=1)
    dm.setup("fit")
    module.eval()
    pred, true = [], []
    for batch in dm.train_dataloader():
        poses, _ = module.predict_chunk(batch, module.net.init_memory(batch.clips))
        pred.append(poses[..., 0, 3].flatten())
        true.append(batch.rel_poses[..., 0, 3].flatten())
    pred, true = torch.cat(pred).double(), torch.cat(true).double()
    assert len(true) == 48 and true.std() > 0.05  # the two sequences do move at different speeds
    corr = torch.corrcoef(torch.stack([pred, true]))[0, 1]
    # 48 optimizer steps give a clear signal (measured: spread 0.28 / 0.40 x the truth's,
    # correlation 0.70 / 0.71 with run.seed 0 / 1; 24 steps gave 0.12 / 0.31, too near the
    # bound to hold on another machine's world); a constant pose has no spread (0 in eval mode)
    # and no correlation
    assert pred.std() > 0.1 * true.std() and corr > 0.2, (float(pred.std()), float(true.std()), float(corr))


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=False)["state_dict"]


RESUME_COMMON = {
    "trainer.max_epochs": 2,
    "trainer.deterministic": True,
    "trainer.check_val_every_n_epoch": 100,
    "trainer.checkpoint_every_n_steps": 0,
}


@pytest.fixture(scope="module")
def uninterrupted(tiny_world, tmp_path_factory):
    """The reference run of the resume tests (trained once for both stopping points)."""
    root = tmp_path_factory.mktemp("straight")
    cfg = load_config(TINY, tiny_overrides(tiny_world, root, **{"run.name": "straight", **RESUME_COMMON}))
    steps = RecordSteps()
    fit(cfg, [steps])
    return steps, _weights(run_dir(cfg) / "checkpoints" / "last.ckpt")


@pytest.mark.slow
@pytest.mark.parametrize("stop_after", [3, 6])  # mid-epoch, and exactly at the epoch boundary
def test_exact_resume_reproduces_the_uninterrupted_run(tiny_world, tmp_path, stop_after, uninterrupted):
    straight, a = uninterrupted
    cut_cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **{"run.name": "cut", **RESUME_COMMON}))
    first = RecordSteps()
    trainer, _ = fit(cut_cfg, [first, PreemptAt(stop_after)])
    assert len(first.keys) == stop_after and trainer.should_stop
    resumed_cfg = load_config(
        TINY, tiny_overrides(tiny_world, tmp_path, **{"run.name": "cut", "run.ckpt_path": "last", **RESUME_COMMON})
    )
    second = RecordSteps()
    fit(resumed_cfg, [second])

    assert first.keys + second.keys == straight.keys  # the data position continues
    assert first.batches + second.batches == straight.batches == list(range(1, 13))  # and the batch count
    assert len(csv_metrics_files(run_dir(resumed_cfg))) == 2  # the first run's CSV log survives the resume
    assert np.allclose(first.losses + second.losses, straight.losses, rtol=0, atol=1e-6)
    b = _weights(run_dir(resumed_cfg) / "checkpoints" / "last.ckpt")
    assert a.keys() == b.keys()
    assert max((a[k].double() - b[k].double()).abs().max().item() for k in a) <= 1e-6


def _module_and_batch(world, tmp_path, **extra):
    cfg = load_config(TINY, tiny_overrides(world, tmp_path, **extra))
    dm = ClipDataModule(cfg.data, seed=cfg.run.seed, rank=0, world_size=1)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    return DVLO4DModule(to_dict(cfg)), batch


# The memory tests need outputs that depend on the memory and pass gradients at step 0: the
# identity-initialised pose layers (model.pose_init=identity) do neither until trained.
UNTRAINED_BUT_LIVE = {"model.pose_init": "default"}


def test_memory_resets_at_each_clip_and_is_detached_between_sub_clips(tiny_world, tmp_path, monkeypatch, one_thread):
    """What training_step hands the network at every pair of two consecutive batches (clips of
    4 pairs, T_s = 2): empty banks at each clip's first pair, a growing history after it, and a
    memory cut from the graph exactly at the sub-clip boundaries (truncated BPTT)."""
    module, batch = _module_and_batch(tiny_world, tmp_path)
    seen: list[tuple[int, bool]] = []  # (valid frames in the banks, memory attached to a graph)
    estimate = DVLO4D.estimate

    def spy(net, prev, cur, memory):
        seen.append((int(memory.valid.sum()), memory.features.values.grad_fn is not None))
        return estimate(net, prev, cur, memory)

    monkeypatch.setattr(DVLO4D, "estimate", spy)
    clip = first_clip(batch, 2)
    train_on(module, [clip, clip])
    one_clip = [(0, False), (1, True), (2, False), (3, True)]  # pairs 0..3; sub-clips (0, 1), (2, 3)
    assert seen == one_clip + one_clip


def test_a_fresh_clip_gives_the_same_output_whatever_came_before(tiny_world, tmp_path):
    module, batch = _module_and_batch(tiny_world, tmp_path, **UNTRAINED_BUT_LIVE)
    module.eval()
    fresh, _ = module.predict_chunk(batch, module.net.init_memory(2, "cpu"))
    # run other clips first (as a previous batch would), then the same batch from a reset memory
    _, carried = module.predict_chunk(
        dataclasses.replace(batch, grids=batch.grids.flip(0)), module.net.init_memory(2, "cpu")
    )
    # without a reset the history changes the estimate: the memory is really used
    differs, _ = module.predict_chunk(batch, carried)
    assert not torch.equal(fresh, differs)
    again, _ = module.predict_chunk(batch, carried.reset(torch.ones(2, dtype=torch.bool)))
    assert torch.equal(fresh, again)


@pytest.mark.slow
def test_nonfinite_loss_skips_the_step_and_counts(tiny_world, tmp_path):
    cfg = load_config(
        TINY,
        tiny_overrides(
            tiny_world,
            tmp_path,
            **{"run.name": "nan", "trainer.max_nonfinite_steps": 0, "trainer.limit_train_batches": 2},
        ),
    )

    class PoisonTargets(L.Callback):  # the first batch only: the second trains (a run needs one step)
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.before = {k: v.clone() for k, v in pl_module.state_dict().items()}
            if batch_idx == 0:
                batch.rel_poses[:] = float("nan")

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            after = pl_module.state_dict()
            params = dict(pl_module.named_parameters())
            if batch_idx == 0:
                assert all(torch.equal(self.before[k], after[k]) for k in params), "weights changed on a NaN step"

    trainer, module = fit(cfg, [PoisonTargets()])
    assert module.nonfinite_steps == 2  # both sub-clips of the first batch skipped
    assert trainer.global_step == 2  # the second batch's two sub-clips stepped
    ckpt = torch.load(run_dir(cfg) / "checkpoints" / "last.ckpt", weights_only=False)
    assert ckpt["dvlo4d_nonfinite_steps"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values())


def test_nonfinite_limit_stops_and_poisoned_weights_are_never_saved(tiny_world, tmp_path):
    module, batch = _module_and_batch(tiny_world, tmp_path, **{"trainer.max_nonfinite_steps": 1})
    with pytest.raises(FloatingPointError, match="max_nonfinite_steps=1"):
        module.nonfinite.skip("loss", batch.keys)
    with torch.no_grad():
        next(module.parameters()).fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite parameters"):
        module.on_save_checkpoint({})


def test_failed_checkpoint_write_keeps_the_previous_file(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"step": 1}, path)
    good = path.read_bytes()

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", disk_full)
    io.save_checkpoint({"step": 2}, path)
    assert path.read_bytes() == good and io.failed_saves == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]  # no temporary left behind
    monkeypatch.undo()
    assert torch.load(path, weights_only=False)["step"] == 1


def test_lr_schedule_is_the_papers_step_decay(tiny_world, tmp_path):
    module, _ = _module_and_batch(tiny_world, tmp_path)
    lrs = [1e-3 * module.lr_factor(e) for e in range(500)]
    assert lrs[0] == lrs[12] == 1e-3 and math.isclose(lrs[13], 7e-4) and math.isclose(lrs[26], 4.9e-4)
    assert math.isclose(lrs[499], 1e-5) and min(lrs) == lrs[499]
    opt = module.configure_optimizers()
    assert len(opt.param_groups) == 2 and math.isclose(opt.param_groups[1]["lr"] / opt.param_groups[0]["lr"], 0.1)


def test_memory_warmup_hides_the_banks_from_every_training_pair(tiny_world, tmp_path):
    module, batch = _module_and_batch(
        tiny_world, tmp_path, **{"optim.memory_warmup_epochs": 1, "model.head_dropout": 0.0}
    )
    module.train()
    with torch.no_grad():  # the identity-initialised pose layers ignore their input until trained
        for p in module.parameters():
            if p.dim() > 1 and (p == 0).all():
                p.normal_(0.0, 0.05)
    B, T = batch.clips, batch.pairs

    def fresh_memory_each_pair() -> list:
        outs, prev = [], encode_frame(module.net, batch, 0)
        for i in range(T):
            cur = encode_frame(module.net, batch, i + 1)
            outs.append(module.net.estimate(prev, cur, module.net.init_memory(B)))
            prev = cur
        return outs

    with torch.no_grad():
        torch.manual_seed(0)
        warm, memory = module.walk_pairs(batch, 0, T, module.net.init_memory(B))
        torch.manual_seed(0)
        reference = fresh_memory_each_pair()
        module.cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **{"model.head_dropout": 0.0}))
        torch.manual_seed(0)
        after, _ = module.walk_pairs(batch, 0, T, module.net.init_memory(B))
    assert memory.valid.sum(1).tolist() == [1] * B  # only the last pair, pushed into emptied banks
    for w, r in zip(warm, reference):
        assert torch.equal(w.t_re, r.t_re) and torch.equal(w.q_re, r.q_re)
    # after the warm-up the banks are carried: from the second pair on the poses differ
    assert torch.equal(after[0].t_re, reference[0].t_re)
    assert all(not torch.allclose(a.t_re, r.t_re) for a, r in zip(after[1:], reference[1:]))


def test_a_checkpoint_config_without_later_keys_keeps_its_trained_behaviour():
    from dvlo4d.config import legacy_defaults

    cfg = to_dict(load_config(TINY))
    old = {**cfg, "model": {k: v for k, v in cfg["model"].items() if k not in ("tiu_update", "tiu_activation")}}
    assert DVLO4DModule(old).net.update.mode == "direct"  # written before tiu_update existed
    # the network built from the stored model section alone reads it the same way (one source)
    alone = DVLO4D(old["model"])
    assert alone.update.mode == "direct" and isinstance(alone.interaction.head_q[1], torch.nn.ReLU)
    assert isinstance(DVLO4DModule(old).net.interaction.head_q[1], torch.nn.ReLU)  # before tiu_activation
    # a checkpoint of the residual update, written before tiu_activation: residual, ReLU
    mid = {**cfg, "model": {k: v for k, v in cfg["model"].items() if k != "tiu_activation"}}
    assert DVLO4DModule(mid).net.update.mode == "residual"
    assert isinstance(DVLO4DModule(mid).net.update.head_q[1], torch.nn.ReLU)
    new = DVLO4DModule(cfg).net
    assert new.update.mode == cfg["model"]["tiu_update"] == "residual"
    assert cfg["model"]["tiu_activation"] == "leaky_relu"
    assert all(
        isinstance(mlp[1], torch.nn.LeakyReLU) and mlp[1].negative_slope == 0.1
        for mlp in (
            new.interaction.head_q,
            new.interaction.head_t,
            new.update.encode_q,
            new.update.encode_t,
            new.update.head_q,
            new.update.head_t,
        )
    )
    assert legacy_defaults(cfg) is cfg
