"""BatchNorm statistics ignore invalid neighbour slots. An empty slot carries whatever
its index gathered; in training mode it must not move the mean and variance that the valid
slots are normalised with, so a set conv's or a cost volume's output does not depend on it."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch

from dvlo4d.model.grouping import valid_points
from dvlo4d.model.layers import ChannelLastBatchNorm, shared_mlp
from tests.helpers.network import tiny_network


def test_statistics_are_those_of_the_valid_positions_only():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 20, 6, 5, generator=g) * 2 + 1  # (B, N, K, C)
    valid = torch.rand(3, 20, 6, generator=g) < 0.6
    bn, ref = ChannelLastBatchNorm(5), torch.nn.BatchNorm1d(5)
    out = bn.train()(x, valid)
    expected = ref.train()(x[valid])  # an independent BatchNorm over the valid rows
    assert torch.allclose(out[valid], expected, atol=1e-5)
    assert torch.allclose(bn.running_mean, ref.running_mean, atol=1e-6)
    assert torch.allclose(bn.running_var, ref.running_var, atol=1e-5)
    # invalid contents, even NaN, change nothing at the valid positions
    poisoned = torch.where(valid.unsqueeze(-1), x, torch.full_like(x, float("nan")))
    assert torch.allclose(ChannelLastBatchNorm(5).train()(poisoned, valid)[valid], expected, atol=1e-5)
    # without a mask it is the plain BatchNorm over every position, and eval uses running statistics
    assert torch.allclose(
        ChannelLastBatchNorm(5).train()(x), torch.nn.BatchNorm1d(5).train()(x.reshape(-1, 5)).view(x.shape), atol=1e-5
    )
    assert torch.allclose(bn.eval()(x, valid), ref.eval()(x.reshape(-1, 5)).view(x.shape), atol=1e-5)


def test_shared_mlp_passes_the_mask_to_every_batchnorm():
    g = torch.Generator().manual_seed(1)
    mlp = shared_mlp(4, [8, 8]).train()
    x = torch.randn(2, 10, 5, 4, generator=g)
    valid = torch.rand(2, 10, 5, generator=g) < 0.5
    other = torch.where(valid.unsqueeze(-1), x, torch.randn(x.shape, generator=g) * 100)
    a, b = mlp(x, valid), mlp(other, valid)
    assert torch.allclose(a[valid], b[valid], atol=1e-5)
    assert not torch.allclose(mlp(x)[valid], mlp(other)[valid], atol=1e-3)  # unmasked statistics would move


def _changed_at_empty_pixels(xyz: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
    """``feat`` with wild values where the grid pixel is empty (an invalid slot when gathered)."""
    empty = ~valid_points(xyz)
    assert empty.any() and (~empty).any()
    return torch.where(empty.unsqueeze(-1), torch.full_like(feat, 50.0), feat)


def test_set_conv_and_cost_volume_outputs_ignore_invalid_slots():
    net, args = tiny_network()
    net.train()
    with torch.no_grad():
        enc1 = net.encode(args[0])
        enc2 = net.encode(args[1])
        xyz0, f0 = enc1.xyz[0], enc1.features[0]
        conv = net.encoder.points[1]
        changed = _changed_at_empty_pixels(xyz0, f0)
        outs = []
        for feats in (f0, changed):
            torch.manual_seed(5)  # the same random-K neighbours both times
            outs.append(conv(xyz0, feats)[1])
        assert torch.allclose(outs[0], outs[1], atol=1e-5)

        cv = net.coarse.cost_volume
        xyz1, f1, xyz2, f2 = enc1.xyz[2], enc1.features[2], enc2.xyz[2], enc2.features[2]  # its level (32 channels)
        cost = []
        for feats in (f2, _changed_at_empty_pixels(xyz2, f2)):
            torch.manual_seed(6)
            cost.append(cv(xyz1, f1, xyz2, feats))
        assert torch.isfinite(cost[0]).all() and torch.allclose(cost[0], cost[1], atol=1e-5)


class RecordBatchNorm(L.Callback):
    """After the first training batch: this rank's running mean of one point-branch BatchNorm."""

    def __init__(self, out: str) -> None:
        self.out = out

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if batch_idx == 0:
            bn = next(m for m in pl_module.net.modules() if isinstance(m, ChannelLastBatchNorm))
            kinds = sorted({type(m).__name__ for m in pl_module.net.modules() if "BatchNorm" in type(m).__name__})
            torch.save(
                {"mean": bn.running_mean.clone(), "sync": bn.sync, "kinds": kinds},
                Path(self.out) / f"rank{trainer.global_rank}.pt",
            )


@pytest.mark.slow
def test_sync_batchnorm_gives_every_rank_the_global_statistics(tiny_world, tmp_path):
    """Two ranks on different clips: with ``trainer.sync_batchnorm`` their running statistics
    after a step are the same (those of the global batch)."""
    from dvlo4d.config import load_config
    from dvlo4d.training.train import fit
    from tests.helpers.paths import REPO, free_port
    from tests.helpers.tiny_runs import tiny_overrides

    out = tmp_path / "ranks"
    out.mkdir()
    cfg = load_config(
        REPO / "conf" / "experiment" / "tiny.yaml",
        tiny_overrides(
            tiny_world,
            tmp_path / "runs",
            **{
                "trainer.sync_batchnorm": True,
                "trainer.devices": 2,
                "trainer.strategy": "ddp_spawn",
                "trainer.accelerator": "cpu",
                "trainer.limit_train_batches": 1,
                "trainer.check_val_every_n_epoch": 100,
                "trainer.checkpoint_every_n_steps": 0,
            },
        ),
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DVLO4D_DDP_TIMEOUT_S", "60")
        mp.setenv("MASTER_ADDR", "127.0.0.1")
        mp.setenv("MASTER_PORT", str(free_port()))
        fit(cfg, [RecordBatchNorm(str(out))])
    ranks = [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(2)]
    assert all(r["sync"] for r in ranks) and "BatchNorm2d" not in ranks[0]["kinds"]
    assert "ChannelFirstBatchNorm" in ranks[0]["kinds"]  # the image FPN's, synchronised too
    assert not torch.equal(ranks[0]["mean"], torch.zeros_like(ranks[0]["mean"]))
    assert torch.allclose(ranks[0]["mean"], ranks[1]["mean"], atol=1e-6)
