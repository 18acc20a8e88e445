"""Every config under conf/experiment/ablation/ reproduces its paper table row: it cites the right
table, loads at paper size with the keys its row changes, and builds and trains (one batch at
tiny size, with its own keys on top of tiny.yaml)."""
from __future__ import annotations

import math

import pytest
import torch
from omegaconf import OmegaConf

from dvlo4d.config import _yaml_chain, load_config, to_dict
from dvlo4d.data.datamodule import ClipDataModule
from dvlo4d.training.lit import DVLO4DModule

from .conftest import REPO, first_clip, tiny_overrides, train_on

ABLATION = REPO / "conf" / "experiment" / "ablation"
PAPER = REPO / "conf" / "experiment" / "kitti_paper.yaml"
TINY = REPO / "conf" / "experiment" / "tiny.yaml"

# config -> (the table its first line must cite, the keys its row changes at paper size)
ROWS = {
    "no_sqf": ("Table VI", {"model.fusion": "none"}),
    "no_tiu": ("Table VI", {"model.use_tiu": False}),
    "no_cal": ("Table VI", {"data.sub_clip_len": 1}),
    "fusion_query": ("Table VII", {"model.fusion": "query"}),
    "fusion_attention": ("Table VII", {"model.fusion": "attention"}),
    "fusion_cnn": ("Table VII", {"model.fusion": "cnn"}),
    "fusion_clustering": ("Table VII", {"model.fusion": "clustering"}),
    "ts1_th30": ("Table VIII", {"data.sub_clip_len": 1, "model.history_len": 30}),
    "ts1_th30_equal_steps": ("Table VIII", {"data.sub_clip_len": 1, "optim.sub_clips_per_step": 3}),
    "ts3_th15": ("Table VIII", {"data.sub_clip_len": 3, "model.history_len": 15}),
    "ts3_th45": ("Table VIII", {"data.sub_clip_len": 3, "model.history_len": 45}),
    "robust_5hz": ("Table V", {"data.frame_step": 2}),
}


def test_every_ablation_config_is_listed_here():
    assert sorted(p.stem for p in ABLATION.glob("*.yaml")) == sorted(ROWS)


@pytest.mark.parametrize("name", sorted(ROWS))
def test_ablation_config_cites_its_table_and_changes_its_row_only(name):
    table, changed = ROWS[name]
    path = ABLATION / f"{name}.yaml"
    first = path.read_text().splitlines()[0]
    assert first.startswith(f"# {table} "), first
    cfg, paper = load_config(path), load_config(PAPER)
    for key, value in changed.items():
        assert OmegaConf.select(cfg, key) == value, key
    # every other model / loss / optim value is the paper model's
    for section in ("model", "loss", "optim"):
        for key, value in to_dict(paper[section]).items():
            if f"{section}.{key}" not in changed and not (name.startswith("fusion_") and key in ("fusion_window",
                                                                                                 "cluster_region")):
                assert to_dict(cfg[section])[key] == value, f"{section}.{key}"


def _row_overrides(name: str) -> dict[str, object]:
    """The keys the ablation's own YAML chain sets on top of kitti_paper.yaml (run names and shard
    paths left out), as dotted overrides for tiny.yaml."""
    chain = _yaml_chain(ABLATION / f"{name}.yaml")[1:]  # [0] is kitti_paper.yaml
    own = OmegaConf.to_container(OmegaConf.merge(*chain))
    own.pop("run", None)
    flat = {}
    for section, values in own.items():
        for key, value in values.items():
            if not key.endswith("_shards"):
                flat[f"{section}.{key}"] = value
    return flat


@pytest.fixture(scope="module")
def tiny_batch(tiny_world, tmp_path_factory):
    cfg = load_config(TINY, tiny_overrides(tiny_world, tmp_path_factory.mktemp("abl")))
    dm = ClipDataModule(cfg.data, seed=cfg.run.seed, rank=0, world_size=1)
    dm.setup("fit")
    return next(iter(dm.train_dataloader()))


@pytest.mark.parametrize("name", sorted(ROWS))
def test_ablation_config_builds_and_takes_a_training_step(name, tiny_world, tiny_batch, tmp_path, one_thread):
    own = _row_overrides(name)
    assert own, f"{name} changes nothing"
    fit_shards = {"data.clip_len": 4 // own.get("data.frame_step", 1)}  # tiny_world's clips hold 4 pairs
    overrides = tiny_overrides(tiny_world, tmp_path, **fit_shards, **{k: str(v).replace(" ", "").replace("'", "")
                                                                      for k, v in own.items()})
    cfg = load_config(TINY, overrides)
    for key, value in own.items():
        assert OmegaConf.select(cfg, key) == value, key
    module = DVLO4DModule(to_dict(cfg))
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    batch = tiny_batch
    if cfg.data.frame_step != 1:  # the datamodule's job for a real run; here: pairs t-2 -> t by hand
        batch = ClipDataModule(cfg.data, seed=0, rank=0, world_size=1)
        batch.setup("fit")
        batch = next(iter(batch.train_dataloader()))
    batch = first_clip(batch, cfg.data.sub_clip_len, pairs=2)
    trainer = train_on(module, [batch])
    T = batch["rel_poses"].shape[1]
    sub_clips = math.ceil(T / cfg.data.sub_clip_len)
    assert trainer.global_step == math.ceil(sub_clips / cfg.optim.sub_clips_per_step)
    changed = [n for n, p in module.named_parameters() if not torch.equal(p, before[n])]
    assert changed and module.nonfinite_steps == 0
    if cfg.model.fusion != "none":  # the row's fuser is trained
        assert any(".local." in n for n in changed), name
