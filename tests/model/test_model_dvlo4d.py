"""The whole network: shapes at both sizes, gradients, determinism, switches, checkpointing."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from dvlo4d.config import load_config
from dvlo4d.model.config import ModelConfig
from dvlo4d.model.frame_inputs import FrameInputs
from dvlo4d.model.network import DVLO4D
from tests.helpers.network import filled_memory, perturb_zero_initialised, street_inputs, tiny_network
from tests.helpers.paths import REPO

TINY = REPO / "conf" / "experiment" / "tiny.yaml"
PAPER = REPO / "conf" / "experiment" / "kitti_paper.yaml"


def test_configs_load_and_validate():
    for path in (TINY, PAPER):
        cfg = load_config(path)
        m = ModelConfig.from_any(cfg.model)
        assert m is cfg.model and m.validated  # the typed section of load_config, checked there
        written = OmegaConf.to_container(OmegaConf.load(path)).get("model") or {}
        assert written and all(getattr(m, k) == v for k, v in written.items())  # every key as written
        net = DVLO4D(m)
        assert len(net.refine) == m.num_levels - 1 == len(m.strides) - 1  # one refinement per finer level
    three = {
        k: v[:3]
        for k, v in dataclasses.asdict(ModelConfig()).items()
        if k
        in ("strides", "channels", "sa_hidden", "sa_windows", "sa_k", "sa_radius", "image_channels", "image_strides")
    }
    three.update(cost_windows=[[11, 41], [7, 25]], cost_radius=[1.0, 2.0], up_radius=[3.0, 6.0])
    assert ModelConfig.from_any(three).num_levels == 3
    assert ModelConfig.from_any(load_config(PAPER).model) == ModelConfig()  # paper = the defaults
    with pytest.raises(ValueError, match="sa_k"):
        ModelConfig.from_any({"sa_k": [1, 2]})
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_any({"no_such_key": 1})
    with pytest.raises(ValueError, match="model.fusion: one of query, attention, cnn, clustering, none"):
        ModelConfig.from_any({"fusion": "swin"})


def test_checkpoints_with_the_old_parameter_names_load_exactly():
    """Before the one MLP builder, shared MLPs held ``linears.i`` / ``norms.i`` and the level fusion
    ``sqf``; such a state dict loads (strict) into the same values."""
    net, _ = tiny_network()
    new = net.state_dict()

    def old_name(key: str) -> str:
        key = key.replace(".local.", ".sqf.")
        return re.sub(
            r"\.(mlp1?|mlp2|mlp3|mlp|predict_mask|predict_embedding)\.(\d+)\.",
            lambda m: f".{m.group(1)}.{'norms' if int(m.group(2)) % 3 else 'linears'}.{int(m.group(2)) // 3}.",
            key,
        )

    old = {old_name(k): v.clone() + 1.0 for k, v in new.items()}
    assert (
        any(".linears.0." in k for k in old) and any(".norms.1." in k for k in old) and any(".sqf." in k for k in old)
    )
    fresh, _ = tiny_network()
    fresh.load_state_dict(old, strict=True)
    assert all(torch.equal(fresh.state_dict()[k], v + 1.0) for k, v in new.items())


def test_tiny_shapes_at_every_level_and_memory_grows():
    net, args = tiny_network()
    net.eval()
    enc = net.encode(args[1])
    expected = [(8, 64, 8), (4, 32, 16), (4, 16, 32), (4, 8, 64)]
    assert [tuple(x.shape) for x in enc.xyz] == [(2, h, w, 3) for h, w, _ in expected]
    assert [tuple(f.shape) for f in enc.features] == [(2, h, w, c) for h, w, c in expected]
    for x, f in zip(enc.xyz, enc.features):  # empty pixels have zero features at every level
        assert (f[~(x != 0).any(-1)] == 0).all()
    mem = net.init_memory(2)
    with torch.no_grad():
        for i in range(3):
            out = net(*args, mem)
            mem = out.memory
            assert mem.valid.sum(1).tolist() == [i + 1] * 2
    assert len(out.q) == len(out.t) == 4
    for q, t in zip([*out.q, out.q_re], [*out.t, out.t_re]):
        assert q.shape == (2, 4) and t.shape == (2, 3)
        assert torch.allclose(q.norm(dim=-1), torch.ones(2), atol=1e-5)
    assert torch.equal(mem.poses.values[:, -1], torch.cat([out.q_re, out.t_re], -1))
    assert torch.equal(mem.features.values[:, -1], out.e_ego)


def test_paper_size_forward_on_cpu_batch_1():
    cfg = load_config(PAPER)
    torch.manual_seed(0)
    net = DVLO4D(cfg.model).eval()
    args = street_inputs(1, 64, 1800, 384, 1296)
    with torch.no_grad():
        enc = net.encode(args[1])
        out = net.estimate(net.encode(args[0]), enc, net.init_memory(1))
    assert [tuple(f.shape[1:]) for f in enc.features] == [(16, 225, 16), (8, 113, 32), (4, 57, 64), (4, 29, 128)]
    assert [int(np.prod(f.shape[1:3])) for f in enc.features] == [3600, 904, 228, 116]  # the paper's queries
    image_levels = net.encoder.image(args[1].image.flatten(0, 1))
    assert [tuple(f.shape[1:]) for f in image_levels] == [(16, 64, 216), (32, 32, 108), (64, 16, 54), (128, 8, 27)]
    assert all(torch.isfinite(q).all() for q in [*out.q, *out.t, out.q_re, out.t_re])
    assert out.memory.history_len == 30 and out.e_ego.shape == (1, 64)


def test_gradients_reach_every_parameter_including_the_image_encoder():
    net, args = tiny_network()
    net.train()
    perturb_zero_initialised(net)
    out = net(*args, filled_memory(net, 2, 3))
    loss = (
        sum(q.sum() * (i + 1) + t.sum() for i, (q, t) in enumerate(zip(out.q, out.t))) + out.q_re.sum() + out.t_re.sum()
    )
    loss.backward()
    dead = [n for n, p in net.named_parameters() if p.grad is None or not (p.grad != 0).any()]
    assert dead == []
    image = [p for n, p in net.named_parameters() if n.startswith("encoder.image.")]
    assert image and all((p.grad != 0).any() for p in image)  # never detached (DVLO's GlobalFuser bug)


def test_eval_is_deterministic_and_encode_estimate_equals_forward():
    net, args = tiny_network()
    net.eval()
    mem = filled_memory(net, 2, 2)
    with torch.no_grad():
        a = net(*args, mem)
        torch.manual_seed(123)  # the global RNG must not matter in evaluation
        b = net(*args, mem)
        prev = net.encode(args[0])
        cur = net.encode(args[1])
        c = net.estimate(prev, cur, mem)
    for x, y, z in zip([*a.q, *a.t, a.q_re, a.t_re], [*b.q, *b.t, b.q_re, b.t_re], [*c.q, *c.t, c.q_re, c.t_re]):
        assert torch.equal(x, y) and torch.equal(x, z)


def test_ablation_switches():
    net, args = tiny_network(use_tiu=False)
    net.eval()
    with torch.no_grad():
        out = net(*args, net.init_memory(2))
    assert torch.equal(out.q_re, out.q[-1]) and torch.equal(out.t_re, out.t[-1])
    assert not hasattr(net, "interaction") and hasattr(net, "coarse_head")
    net, args = tiny_network(fusion="none", history_len=4)
    net.eval()
    assert not any(n.startswith("encoder.image") or ".fusion." in n for n, _ in net.named_parameters())
    with torch.no_grad():
        out = net(FrameInputs(args[0].grid), FrameInputs(args[1].grid), net.init_memory(2))  # scans only
    assert out.memory.history_len == 4 and out.q_re.shape == (2, 4)
    with pytest.raises(ValueError, match="T_h"):
        net(*args, DVLO4D(load_config(TINY).model).init_memory(2))


def test_activation_checkpointing_gives_the_same_gradients():
    grads = []
    for ckpt in (False, True):
        net, args = tiny_network(activation_checkpointing=ckpt)
        net.train()
        torch.manual_seed(5)  # same random-K draws and dropout masks in both runs
        out = net(*args, filled_memory(net, 2, 2))
        (sum(q.sum() + t.sum() for q, t in zip(out.q, out.t)) + out.t_re.sum()).backward()
        grads.append({n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for n in grads[0]:
        assert torch.allclose(grads[0][n], grads[1][n], atol=1e-5, rtol=1e-4), n


def test_identity_pose_init_starts_every_output_at_the_identity():
    net, args = tiny_network()
    net.eval()
    with torch.no_grad():
        out = net(*args, filled_memory(net, 2, 3))
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(2, 4)
    for q, t in zip([*out.q, out.q_re], [*out.t, out.t_re]):
        assert torch.allclose(q, identity, atol=1e-7) and torch.allclose(t, torch.zeros(2, 3), atol=1e-7)
    default, _ = tiny_network(pose_init="default")  # PyTorch's init, as the reference code: arbitrary rotations
    with torch.no_grad():
        out = default.eval()(*args, default.init_memory(2))
    angles = [float(2 * torch.arccos(q[:, 0].abs().clamp(max=1)).max()) for q in out.q]
    assert max(angles) > math.radians(10)
    with pytest.raises(ValueError, match="pose_init"):
        tiny_network(pose_init="zeros")
    with pytest.raises(ValueError, match="tiu_activation"):
        tiny_network(tiu_activation="gelu")


def test_a_fusing_network_refuses_a_frame_without_its_images_and_a_lidar_only_one_ignores_them():
    net, (prev, cur) = tiny_network()
    scans_only = (FrameInputs(prev.grid), dataclasses.replace(cur, image_size=None))
    for frame in scans_only:
        assert not frame.has_images
        with pytest.raises(ValueError, match="needs image, lidar_to_image and image_size"):
            net.encode(frame)
    lidar_only, _ = tiny_network(fusion="none")
    lidar_only.eval()
    with torch.no_grad():
        a = lidar_only(prev, cur, lidar_only.init_memory(2))
        b = lidar_only(FrameInputs(prev.grid), FrameInputs(cur.grid), lidar_only.init_memory(2))
    assert torch.equal(a.q_re, b.q_re) and torch.equal(a.t_re, b.t_re)
    moved = FrameInputs(prev.grid).to("cpu")  # None fields stay None
    assert moved.image is None and torch.equal(moved.grid, prev.grid) and moved.batch_size == 2
