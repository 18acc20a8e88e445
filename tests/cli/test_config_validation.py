"""One validation for all commands.

Everything ``fit`` would refuse later (or train with silently), ``load_config`` refuses first, so
``dvlo4d config`` does too: the message names the key and what it may be.
"""

from __future__ import annotations

import pytest

from dvlo4d.cli import main as cli_main
from dvlo4d.config import load_config
from dvlo4d.config.checks import AUG_PER, LR_SCALINGS, PRECISIONS
from dvlo4d.errors import ConfigError
from tests.helpers.paths import REPO

TINY = REPO / "conf" / "experiment" / "tiny.yaml"

REFUSED = [
    ("model.fusion=nonsense", "model.fusion: one of query, attention, cnn, clustering, none, got 'nonsense'"),
    ("model.pose_solver=svd", "model.pose_solver: one of regression, procrustes, point_to_plane, got 'svd'"),
    ("model.fine_cost_target=grid", "model.fine_cost_target: 'level' or 'input'"),
    ("model.pose_init=zeros", "model.pose_init: 'identity' or 'default'"),
    ("model.tiu_update=sum", "model.tiu_update: 'direct', 'residual' or 'anchored'"),
    ("model.tiu_activation=gelu", "model.tiu_activation: 'leaky_relu' or 'relu'"),
    ("model.channels=[8,16]", "model.channels: 2 entries for 4 levels"),
    ("model.cost_radius=[1.0]", "model.cost_radius: needs 3 entries"),
    (
        "model.strides=[[2],[2,2],[1,2],[1,2]]",
        "model.strides=[[2], [2, 2], [1, 2], [1, 2]] must be a list of [rows, cols]",
    ),
    ("model.sa_k=[8,0,8,8]", "model.sa_k=[8, 0, 8, 8] must be a list of integers >= 1"),
    ("model.sqf_heads=3", "model.sqf_heads: 3 does not divide 8 channels"),
    ("loss.alpha=[1.0,1.0]", "loss.alpha has 2 weights, the model 4 pose levels"),
    ("trainer.precision=nonsense", "trainer.precision='nonsense' must be one of 32-true, 32, 16-mixed"),
    ("trainer.devices=0", 'trainer.devices=0 must be a device count >= 1, -1 (all), "auto"'),
    ("trainer.devices=[]", "trainer.devices=[] must be"),
    ("trainer.devices=[0,0]", "trainer.devices=[0, 0] must be"),
    ("trainer.devices=two", "trainer.devices='two' must be"),
    ("trainer.accelerator=quantum", "trainer.accelerator='quantum' must be one of auto, cpu, gpu"),
    ("data.sub_clip_len=9", "data.sub_clip_len=9 must be <= data.clip_len=8"),
    ("data.aug_per=batch", "data.aug_per='batch' must be one of frame, clip"),
    ("data.cache_mb=64", "data.cache_mb > 0 needs data.augment=false"),
    ("data.remote_timeout_s=0", "data.remote_timeout_s=0.0 must be > 0"),
    ("data.global_batch_size=0", "data.global_batch_size=0 must be >= 1"),
    ("optim.lr_scaling=cubic", "optim.lr_scaling='cubic' must be one of none, linear, sqrt"),
    ("optim.base_batch_size=0", "optim.base_batch_size=0 must be >= 1"),
    ("optim.sub_clips_per_step=0", "optim.sub_clips_per_step=0 must be >= 1"),
]


@pytest.mark.slow
@pytest.mark.parametrize("override,message", REFUSED, ids=[o for o, _ in REFUSED])
def test_dvlo4d_config_refuses_what_fit_would_refuse_naming_the_key(override, message, capsys):
    with pytest.raises(ConfigError) as err:
        load_config(TINY, [override])
    assert message in str(err.value)
    assert cli_main(["config", "--config", str(TINY), override]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "override",
    [
        "trainer.devices=1",
        "trainer.devices=-1",
        "trainer.devices=auto",
        "trainer.devices=[0,1]",
        "trainer.devices='0,1'",
        "trainer.devices='2'",
        "trainer.precision=bf16-mixed",
        "trainer.precision=16-mixed",
        "trainer.precision=32",
        "trainer.precision=64-true",
        "data.sub_clip_len=8",
        "data.global_batch_size=null",
        "optim.lr_scaling=sqrt",
        "data.cache_mb=64 data.augment=false data.num_workers=0",
    ],
)
def test_what_lightning_and_the_project_accept_passes(override):
    load_config(TINY, override.split(" "))


def test_a_key_the_schema_does_not_have_yet_is_skipped(monkeypatch):
    from dvlo4d.config import checks as config_checks

    monkeypatch.setitem(config_checks.RULES, "data.not_in_the_schema", config_checks._at_least(1))
    load_config(TINY)


def test_the_name_lists_match_the_code_that_dispatches_on_them():
    from typing import get_args

    import lightning.fabric.plugins.precision.precision as lightning_precision

    schedule = pytest.importorskip("dvlo4d.training.schedule")
    assert AUG_PER == ("frame", "clip") and LR_SCALINGS == schedule.LR_SCALINGS  # the modes transforms.py knows
    accepted = {
        str(p)
        for p in (
            *get_args(lightning_precision._PRECISION_INPUT_STR),
            *get_args(lightning_precision._PRECISION_INPUT_STR_ALIAS),
            *get_args(lightning_precision._PRECISION_INPUT_INT),
        )
    }
    assert set(PRECISIONS) <= accepted


def test_the_model_section_is_validated_once_from_load_config_to_the_lightning_module(monkeypatch):
    from dvlo4d.config import replaced, to_dict
    from dvlo4d.model.config import ModelConfig
    from dvlo4d.training.lit import DVLO4DModule

    checks = []
    check = ModelConfig._check
    monkeypatch.setattr(ModelConfig, "_check", lambda self: checks.append(self) or check(self))
    cfg = load_config(TINY)
    module = DVLO4DModule(cfg)
    assert len(checks) == 1 and module.net.cfg is cfg.model  # the typed section, as load_config checked it
    DVLO4DModule(to_dict(cfg))  # a stored config (a checkpoint's hyper-parameters): checked once more, as read
    assert len(checks) == 2
    # a section changed after the check was never validated: it is checked, and refused
    with pytest.raises(ConfigError, match="model.solver_iterations"):
        DVLO4DModule(replaced(cfg, model={"solver_iterations": 0}))
