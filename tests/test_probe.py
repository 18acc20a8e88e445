"""Pair probes: a network that registers and one that guesses from single frames are told apart."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dvlo4d.data import kitti as K
from dvlo4d.data.shards import read_kitti_clip
from dvlo4d.data.transforms import ClipTransform
from dvlo4d.probe import probe_pairs

from .test_shards import make_kitti

REPO = Path(__file__).resolve().parent.parent


class _Net:
    def __init__(self, guess: float | None):
        self.guess = guess

    def init_memory(self, batch_size, device=None):
        return None

    def estimate(self, prev, cur, memory):
        B = prev.shape[0]
        dx = torch.full((B,), self.guess) if self.guess is not None else cur - prev
        t = torch.stack([dx, torch.zeros(B), torch.zeros(B)], -1)
        return SimpleNamespace(q_re=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(B, 4), t_re=t)


class _Module(torch.nn.Module):
    """Encodes frame i as its true position along LiDAR x; estimates by differencing (an ideal
    registration) or returns a fixed forward motion whatever the frames (a pure guess)."""

    def __init__(self, guess: float | None = None):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.net = _Net(guess)

    def _encode_frame(self, batch, i):
        # p_prev = R p_cur + t: frame i+1 sits at t_i in frame i (straight, near-zero rotation)
        steps = batch["rel_poses"][:, :, 0, 3].double()
        return torch.cat([torch.zeros(steps.shape[0], 1, dtype=steps.dtype), steps.cumsum(1)], 1)[:, i].float()


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    make_kitti(root, {"00": 12})
    seq = K.open_sequence(root, "00")
    return [read_kitti_clip(seq, first, 6) for first in (0, 5)]


def _transform():
    return ClipTransform(16, 128, 2.0, -24.8, 30.0, 32, 96)


def test_an_ideal_registration_flips_reversed_pairs_and_keeps_identical_ones_still(clips):
    truth = np.concatenate([c.rel_poses[:, 0, 3] for c in clips])
    p = probe_pairs(_Module(), clips, _transform())
    assert p.pairs == 10
    assert p.true_forward == pytest.approx(truth.mean(), abs=1e-6)
    assert p.forward == pytest.approx(p.true_forward, abs=1e-5)
    assert p.reversed_forward == pytest.approx(-p.true_forward, abs=1e-5)
    assert p.identical_translation == pytest.approx(0.0, abs=1e-6)
    assert p.forward_corr == pytest.approx(1.0, abs=1e-6) or truth.std() == 0
    assert p.registers


def test_a_guess_from_single_frames_is_flagged(clips):
    p = probe_pairs(_Module(guess=0.6), clips, _transform())
    assert p.forward == p.reversed_forward == pytest.approx(0.6)
    assert p.identical_translation == pytest.approx(0.6)
    assert not p.registers
    assert set(p.as_dict()) == {"pairs", "true_forward", "forward", "reversed_forward", "identical_translation",
                                "forward_corr"}


def test_the_tiny_network_is_probed_in_eval_mode_and_left_as_it_was(clips):
    from dvlo4d.config import load_config, to_dict
    from dvlo4d.lit import DVLO4DModule

    cfg = load_config(REPO / "conf" / "experiment" / "tiny.yaml",
                      ["data.grid_w=128", "data.image_h=32", "data.image_w=96", "model.pose_init=default",
                       "model.strides=[[2,2],[2,2],[1,2],[1,2]]"])
    module = DVLO4DModule(to_dict(cfg)).train()
    p = probe_pairs(module, clips, ClipTransform.from_config(cfg.data, seed=0))
    assert module.training and p.pairs == 10
    assert all(np.isfinite(v) for v in (p.forward, p.reversed_forward, p.identical_translation))
    with pytest.raises(ValueError, match="at least one clip"):
        probe_pairs(module, [], _transform())
