"""Pair probes: a network that registers and one that guesses from single frames are told apart."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dvlo4d.data import kitti as K
from dvlo4d.data.shards import read_kitti_clip
from dvlo4d.data.transforms import ClipTransform
from dvlo4d.evaluation import probe as P
from dvlo4d.evaluation.probe import probe_pairs
from tests.helpers.kitti_files import make_kitti
from tests.helpers.paths import REPO


class _Net(torch.nn.Module):
    def __init__(self, guess: float | None, order_blind_yaw: bool):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.guess, self.order_blind_yaw = guess, order_blind_yaw

    def init_memory(self, batch_size, device=None):
        return None

    def estimate(self, prev, cur, memory):
        B = prev.shape[0]
        dx, dyaw = (torch.full((B,), self.guess), torch.zeros(B)) if self.guess is not None else (cur - prev).unbind(-1)
        if self.order_blind_yaw:  # the turn of the road the two frames show, whichever comes first
            dyaw = torch.where(cur[:, 0] == prev[:, 0], 1.0, (cur - prev)[:, 1].abs())
        t = torch.stack([dx, torch.zeros(B), torch.zeros(B)], -1)
        half = torch.deg2rad(dyaw) / 2
        q = torch.stack([half.cos(), torch.zeros(B), torch.zeros(B), half.sin()], -1)  # about z
        return SimpleNamespace(q_re=q, t_re=t)


class _Module:
    """Encodes frame i as its true position along LiDAR x and its heading (:func:`_encode_truth`);
    estimates by differencing (an ideal registration) or returns a fixed forward motion and no turn
    whatever the frames (a pure guess); ``order_blind_yaw``: the yaw of the unordered pair (the
    fixture turns left only), as a network that reads the bend of the road off the scene."""

    def __init__(self, guess: float | None = None, order_blind_yaw: bool = False):
        self.net = _Net(guess, order_blind_yaw)


def _encode_truth(net, batch, i):
    # p_prev = R p_cur + t: frame i+1 sits at t_i in frame i (straight, near-zero rotation)
    rel = batch.rel_poses.double()
    steps = torch.stack([rel[..., 0, 3], torch.rad2deg(torch.atan2(rel[..., 1, 0], rel[..., 0, 0]))], -1)
    return torch.cat([torch.zeros_like(steps[:, :1]), steps.cumsum(1)], 1)[:, i].float()  # (B, 2)


@pytest.fixture
def truth_encoding(monkeypatch):
    monkeypatch.setattr(P, "encode_frame", _encode_truth)


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    make_kitti(root, {"00": 12})
    seq = K.open_sequence(root, "00")
    return [read_kitti_clip(seq, first, 6) for first in (0, 5)]


def _transform():
    return ClipTransform(
        grid_h=16, grid_w=128, fov_up_deg=2.0, fov_down_deg=-24.8, crop_radius=30.0, image_h=32, image_w=96
    )


def test_an_ideal_registration_flips_reversed_pairs_and_keeps_identical_ones_still(clips, truth_encoding):
    truth = np.concatenate([c.rel_poses[:, 0, 3] for c in clips])
    yaw = np.degrees(np.concatenate([np.arctan2(c.rel_poses[:, 1, 0], c.rel_poses[:, 0, 0]) for c in clips]))
    p = probe_pairs(_Module(), clips, _transform())
    assert p.pairs == 10
    assert p.true_forward == pytest.approx(truth.mean(), abs=1e-6)
    assert p.forward == pytest.approx(p.true_forward, abs=1e-5)
    assert p.reversed_forward == pytest.approx(-p.true_forward, abs=1e-5)
    assert p.identical_translation == pytest.approx(0.0, abs=1e-6)
    assert p.forward_corr == pytest.approx(1.0, abs=1e-6) or truth.std() == 0
    assert yaw.std() > 0.1  # the fixture turns ~1.1 +- 0.3 deg per frame
    assert p.true_yaw_std == pytest.approx(yaw.std(), rel=1e-4)
    assert p.yaw_std == pytest.approx(yaw.std(), rel=1e-3) and p.yaw_corr == pytest.approx(1.0, abs=1e-4)
    assert p.reversed_yaw_corr == pytest.approx(1.0, abs=1e-4) and p.identical_yaw == pytest.approx(0.0, abs=1e-5)
    assert p.registers and p.registers_yaw


def test_a_guess_from_single_frames_is_flagged(clips, truth_encoding):
    p = probe_pairs(_Module(guess=0.6), clips, _transform())
    assert p.forward == p.reversed_forward == pytest.approx(0.6)
    assert p.identical_translation == pytest.approx(0.6)
    assert not p.registers
    assert p.yaw_std == 0.0 and np.isnan(p.yaw_corr)  # a constant yaw has no correlation with the truth
    assert not p.registers_yaw
    assert set(p.as_dict()) == {
        "pairs",
        "true_forward",
        "forward",
        "reversed_forward",
        "identical_translation",
        "forward_corr",
        "true_yaw_std",
        "yaw_std",
        "yaw_corr",
        "reversed_yaw_corr",
        "identical_yaw",
    }


def test_a_yaw_read_off_the_scene_keeps_its_sign_when_the_pair_is_reversed(clips, truth_encoding):
    p = probe_pairs(_Module(order_blind_yaw=True), clips, _transform())
    assert p.registers  # the translation is registered ...
    assert p.yaw_corr == pytest.approx(1.0, abs=1e-4)  # ... and the yaw of normal pairs looks right,
    assert p.reversed_yaw_corr == pytest.approx(-1.0, abs=1e-4)  # but reversed pairs turn the same way
    assert p.identical_yaw == pytest.approx(1.0, abs=1e-5)
    assert not p.registers_yaw


def test_the_tiny_network_is_probed_in_eval_mode_and_left_as_it_was(clips):
    from dvlo4d.config import load_config, to_dict
    from dvlo4d.training.lit import DVLO4DModule

    cfg = load_config(
        REPO / "conf" / "experiment" / "tiny.yaml",
        [
            "data.grid_w=128",
            "data.image_h=32",
            "data.image_w=96",
            "model.pose_init=default",
            "model.strides=[[2,2],[2,2],[1,2],[1,2]]",
        ],
    )
    module = DVLO4DModule(to_dict(cfg)).train()
    p = probe_pairs(module, clips, ClipTransform.from_config(cfg.data, seed=0))
    assert module.net.training and p.pairs == 10
    assert all(np.isfinite(v) for v in (p.forward, p.reversed_forward, p.identical_translation, p.yaw_std))
    with pytest.raises(ValueError, match="at least one clip"):
        probe_pairs(module, [], _transform())
