"""Every config under conf/experiment/ablation/ is a row of dvlo4d/study/rows.py on the paper
config: it cites its row's table, equals kitti_paper.yaml plus the row's overrides (so the files
and the rows ``dvlo4d study`` trains cannot drift apart), and every row builds and trains (one
batch at tiny size, with the row's overrides on top of tiny.yaml, as the study applies them to
any base)."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from dvlo4d.config import load_config, resolve_config, to_dict
from dvlo4d.data.datamodule import ClipDataModule
from dvlo4d.study.rows import AXES, BY_NAME, ROWS, row_overrides, yaml_overrides
from dvlo4d.training.lit import DVLO4DModule
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import first_clip, tiny_overrides, train_on


def _at(cfg, key: str):
    """The value of a dotted key (``model.fusion``) of a typed config."""
    return functools.reduce(getattr, key.split("."), cfg)


ABLATION = REPO / "conf" / "experiment" / "ablation"
PAPER = REPO / "conf" / "experiment" / "kitti_paper.yaml"
TINY = REPO / "conf" / "experiment" / "tiny.yaml"
WITH_YAML = sorted(r.name for r in ROWS if r.name != "full")  # full is kitti_paper.yaml itself


def test_every_ablation_config_is_a_row_and_every_row_has_one():
    assert sorted(p.stem for p in ABLATION.glob("*.yaml")) == WITH_YAML


def test_the_full_row_is_the_paper_config():
    paper = load_config(PAPER)
    for key, value in AXES.items():
        assert _at(paper, key) == value, key
    assert to_dict(load_config(PAPER, row_overrides("full"))) == to_dict(paper)


@pytest.mark.slow
@pytest.mark.parametrize("name", WITH_YAML)
def test_ablation_yaml_is_the_paper_config_plus_its_row(name):
    row = BY_NAME[name]
    path = ABLATION / f"{name}.yaml"
    first = path.read_text().splitlines()[0]
    assert first.startswith(f"# {row.table} "), first
    assert resolve_config(f"ablation/{name}").resolve() == path.resolve()
    assert to_dict(load_config(path)) == to_dict(load_config(PAPER, yaml_overrides(row)))
    # and the row changes something of the paper model, or says which row it trains as
    paper = load_config(PAPER)
    changed = [k for k, v in row.changes.items() if _at(paper, k) != v]
    assert changed or row.same_as or name.startswith("fusion_"), name


def test_rows_carry_the_papers_figures():
    assert BY_NAME["no_sqf"].paper_change == pytest.approx(0.342, abs=0.001)
    assert BY_NAME["no_tiu"].paper_change == pytest.approx(0.26, abs=0.005)
    assert BY_NAME["no_cal"].paper_change == pytest.approx(0.137, abs=0.001)
    for r in ROWS:
        if r.same_as:
            assert r.overrides == BY_NAME[r.same_as].overrides and r.paper_t_rel == BY_NAME[r.same_as].paper_t_rel


@pytest.fixture(scope="module")
def tiny_batch(tiny_world, tmp_path_factory):
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path_factory.mktemp("abl")))
    dm = ClipDataModule(cfg.data, seed=cfg.run.seed, rank=0, world_size=1)
    dm.setup("fit")
    return next(iter(dm.train_dataloader()))


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BY_NAME))
def test_row_builds_and_takes_a_training_step_on_the_tiny_base(name, tiny_world, tiny_batch, tmp_path, one_thread):
    row = BY_NAME[name]
    fit_shards = {"data.clip_len": 4 // int(row.overrides.get("data.frame_step", 1))}  # tiny_world's clips: 4 pairs
    short = ["data.sub_clip_len=2"] if fit_shards["data.clip_len"] < 3 else []  # 5 Hz: clips of 2 pairs here
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path, **fit_shards) + row_overrides(row) + short)
    for key, value in row.overrides.items():
        if not (short and key == "data.sub_clip_len"):
            assert _at(cfg, key) == value, key
    module = DVLO4DModule(to_dict(cfg))
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    batch = tiny_batch
    if cfg.data.frame_step != 1:  # the datamodule's job for a real run; here: pairs t-2 -> t by hand
        batch = ClipDataModule(cfg.data, seed=0, rank=0, world_size=1)
        batch.setup("fit")
        batch = next(iter(batch.train_dataloader()))
    batch = first_clip(batch, cfg.data.sub_clip_len, pairs=2)
    trainer = train_on(module, [batch])
    T = batch.rel_poses.shape[1]
    sub_clips = math.ceil(T / cfg.data.sub_clip_len)
    assert trainer.global_step == math.ceil(sub_clips / cfg.optim.sub_clips_per_step)
    changed = [n for n, p in module.named_parameters() if not torch.equal(p, before[n])]
    assert changed and module.nonfinite_steps == 0
    if cfg.model.fusion != "none":  # the row's fuser is trained
        assert any(".local." in n for n in changed), name
