"""Test-time interventions (dvlo4d/evaluation/interventions.py) against the plain network, and
``dvlo4d study --diagnose`` end to end on the tiny world: ``none`` reproduces the study's own
figure from the run's checkpoint, a second call scores nothing again, a run whose checkpoint is
gone is left out by name."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from dvlo4d.data.clip_batch import ClipBatch
from dvlo4d.evaluation.interventions import INTERVENTIONS, Intervened
from dvlo4d.study import diagnose as study_diagnose
from dvlo4d.study.rows import select_rows
from dvlo4d.study.runner import Budget, StudySpec, run_study
from tests.helpers.batches import clip_batch
from tests.helpers.network import filled_memory, tiny_network
from tests.helpers.study_world import tiny_study_world


def _pair(net, args, intervention: str, memory):
    """(output, memory in) of one pair through ``Intervened``; the same noise seed each call."""
    wrapped = Intervened(net, intervention, seed=5).eval()
    first, second = args
    with torch.no_grad():
        return wrapped.estimate(wrapped.encode(second), wrapped.encode(first), memory)


def _plain(net, args, memory):
    first, second = args
    with torch.no_grad():
        return net.estimate(net.encode(second), net.encode(first), memory)


def test_none_is_the_network_and_unknown_names_are_refused():
    net, args = tiny_network(pose_init="default")
    net.eval()
    memory = filled_memory(net, 2, 3)
    a, b = _pair(net, args, "none", memory), _plain(net, args, memory)
    assert torch.equal(a.q_re, b.q_re) and torch.equal(a.t_re, b.t_re)
    with pytest.raises(ValueError, match="image_noise"):
        Intervened(net, "no_such_thing")


def test_image_noise_keeps_each_channels_statistics_and_only_moves_fused_models():
    net, args = tiny_network(fusion="query", pose_init="default")
    net.eval()
    image = args[0].image * 3.0 + torch.linspace(-1, 1, 3).view(
        1, 1, 3, 1, 1
    )  # (B, N_c, 3, h, w), channel means differ
    noise = Intervened(net, "image_noise", seed=5).noise_like(image)  # seed 0 would redraw street_inputs' own images
    assert noise.shape == image.shape
    torch.testing.assert_close(noise.mean(dim=(-2, -1)), image.mean(dim=(-2, -1)), atol=0.05, rtol=0)
    torch.testing.assert_close(noise.std(dim=(-2, -1)), image.std(dim=(-2, -1)), atol=0.05, rtol=0.02)
    centred = [x - x.mean(dim=(-2, -1), keepdim=True) for x in (noise, image)]
    corr = torch.corrcoef(torch.stack([c.flatten() for c in centred]))[0, 1]
    assert abs(float(corr)) < 0.02  # no trace of the image's content

    memory = net.init_memory(2)
    fused = _pair(net, args, "image_noise", memory)
    plain = _plain(net, args, memory)
    assert (fused.t_re - plain.t_re).abs().max() > 1e-6  # the fused network reads the image

    lidar_only, args2 = tiny_network(fusion="none", pose_init="default")
    lidar_only.eval()
    a, b = _pair(lidar_only, args2, "image_noise", memory), _plain(lidar_only, args2, memory)
    assert torch.equal(a.t_re, b.t_re) and torch.equal(a.q_re, b.q_re)


@pytest.mark.parametrize("name, level", [("finest_pose", -1), ("coarse_pose", 0)])
def test_pose_interventions_output_one_level_and_store_it_in_the_pose_bank(name, level):
    net, args = tiny_network(use_tiu=True, pose_init="default")
    net.eval()
    memory = filled_memory(net, 2, 3)
    out, plain = _pair(net, args, name, memory), _plain(net, args, memory)
    torch.testing.assert_close(out.q_re, plain.q[level])
    torch.testing.assert_close(out.t_re, plain.t[level])
    assert (out.t_re - plain.t_re).abs().max() > 1e-7  # the TIU's output was something else
    newest = out.memory.poses.values[:, -1]  # (B, 7): the pose the next pair's TIU reads
    torch.testing.assert_close(newest, torch.cat([plain.q[level], plain.t[level]], -1))
    torch.testing.assert_close(out.memory.features.values[:, -1], plain.e_ego)


def test_memory_reset_equals_the_network_with_empty_banks():
    net, args = tiny_network(use_tiu=True, pose_init="default")
    net.eval()
    full = filled_memory(net, 2, 4)
    reset = _pair(net, args, "memory_reset", full)
    empty = _plain(net, args, net.init_memory(2))
    with_memory = _plain(net, args, full)
    torch.testing.assert_close(reset.t_re, empty.t_re)
    torch.testing.assert_close(reset.q_re, empty.q_re)
    assert (with_memory.t_re - empty.t_re).abs().max() > 1e-7  # the memory did matter


@pytest.mark.slow
def test_diagnose_a_study_from_its_checkpoints_resumably(tiny_world, tmp_path, one_thread, monkeypatch):
    out = tmp_path / "study"
    spec = StudySpec(out, select_rows("full"), [0, 1], Budget(steps=2), ["data.batch_size=1"], "tiny")
    world = tiny_study_world(tiny_world, tmp_path)
    run_study(spec, world)
    records = json.loads((out / "results.json").read_text())["records"]
    shutil.rmtree(
        study_diagnose.run_checkpoint(next(r for r in records if r["row"] == "full" and r["seed"] == 1)).parent
    )

    names = ["none", "image_noise", "finest_pose"]
    result = study_diagnose.diagnose_study(out, world, ["full"], names)
    data = json.loads((out / "diagnosis.json").read_text())
    got = [(r["row"], r["seed"], r["intervention"]) for r in data["records"]]
    assert got == [("full", 0, n) for n in names]  # seed 1 lost its checkpoint
    none = data["records"][0]
    full0 = next(r for r in records if r["row"] == "full" and r["seed"] == 0)
    # the checkpoint is the scored network (08 is under 100 m: t_rel is NaN there, the pair error is not)
    assert none["t_err_pair_mean"] == pytest.approx(full0["t_err_pair_mean"], rel=1e-9) and full0["t_err_pair_mean"] > 0
    assert data["records"][1]["t_err_pair_mean"] != none["t_err_pair_mean"]  # the tiny net fuses the image
    assert none["checkpoint_step"] == full0["steps"] == 2 and result["mismatch"] == 0
    assert set(data["records"][1]["validation"]) >= {"t_rel_mean", "r_rel_mean"}
    dependence = data["records"][1]["image_dependence"]["08"]  # image_noise: the fused features' image share
    assert len(dependence) == 4 and all(0 < lv["gate_image"] < 1 and lv["noise_change"] > 0 for lv in dependence)
    table = (out / "diagnosis.md").read_text()
    assert "| full | image_noise | 1 (s0) |" in table and "| full | none | 1 (s0) |" in table

    scored = []
    monkeypatch.setattr("dvlo4d.benchmarks.learning.score_sequences", lambda *a, **k: scored.append(a) or {})
    study_diagnose.diagnose_study(out, world, ["full"], names)  # resumed: all done, nothing scored
    assert scored == [] and len(json.loads((out / "diagnosis.json").read_text())["records"]) == 3
    assert set(INTERVENTIONS) >= set(names)


def test_diagnose_command_names_a_missing_study_and_unknown_interventions(tmp_path, capsys):
    from dvlo4d.cli import main
    from dvlo4d.study.results import Results

    assert main(["study", "--diagnose", "--out", str(tmp_path / "none_here")]) == 2
    assert "no study there to diagnose" in capsys.readouterr().err
    Results(tmp_path / "s" / "results.json").begin(
        {"config": "tiny", "budget": {"steps": 2}, "overrides": [], "world": {}}
    )
    assert main(["study", "--diagnose", "--out", str(tmp_path / "s"), "--interventions", "none,blur"]) == 2
    err = capsys.readouterr().err
    assert "unknown blur" in err and "image_noise" in err


def _batch(args) -> ClipBatch:
    """A collated batch of street_inputs' two frames."""
    first, second = args
    return clip_batch(
        first.batch_size,
        1,
        grids=torch.stack([second.grid, first.grid], 1),
        images=torch.stack([second.image, first.image], 1),
        lidar_to_image=torch.stack([second.lidar_to_image, first.lidar_to_image], 1),
        image_size=first.image_size,
    )


@pytest.mark.parametrize("image_bias, share", [(20.0, 1.0), (-20.0, 0.0)])
def test_image_dependence_follows_the_gates(image_bias, share):
    from dvlo4d.evaluation.fusion_probe import image_dependence
    from dvlo4d.model.fusion import GlobalAdaptiveFusion, LevelFusion

    net, args = tiny_network(fusion="query", pose_init="default")
    for m in net.modules():
        with torch.no_grad():
            if isinstance(m, GlobalAdaptiveFusion):  # saturate the gates: A_L ~ 1, A_P ~ 0 or the reverse
                m.gate_image[-1].bias.fill_(image_bias)
                m.gate_lidar[-1].bias.fill_(-image_bias)
            if isinstance(m, LevelFusion):  # a trained SQF's output bias: F_L is not 0 outside the camera
                m.local.output_proj.bias.fill_(0.1)
    levels = image_dependence(net, _batch(args), seed=5)
    assert len(levels) == net.cfg.num_levels
    for level in levels:
        assert 0.0 < level["points_seen"] < 1.0  # the camera sees part of the 360-degree scan
        assert level["gate_image"] == pytest.approx(share, abs=1e-4)
        assert level["image_term"] == pytest.approx(share, abs=1e-3)  # F_G is F_L, or F_P
        assert level["noise_change"] > 1e-3  # F_L is made of the image (and the bias)
    assert net.training  # the probe leaves the mode as it found it

    lidar_only, args2 = tiny_network(fusion="none")
    assert image_dependence(lidar_only, _batch(args2)) == []
