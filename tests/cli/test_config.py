"""Config composition: schema + YAML chain + overrides; errors name the key."""

from __future__ import annotations

import pytest

from dvlo4d.config import from_dict, load_config, save_config, to_dict
from dvlo4d.config.reference import reference_markdown, reference_rows
from dvlo4d.errors import ConfigError


def test_yaml_chain_and_overrides(tmp_path):
    (tmp_path / "base.yaml").write_text("data:\n  batch_size: 4\n  clip_len: 10\noptim:\n  lr: 0.01\n")
    (tmp_path / "child.yaml").write_text("extends: base.yaml\ndata:\n  clip_len: 20\n")
    cfg = load_config(tmp_path / "child.yaml", ["optim.lr=0.5"])
    assert (cfg.data.batch_size, cfg.data.clip_len, cfg.optim.lr) == (4, 20, 0.5)
    assert cfg.run.seed == 42  # schema default


def test_unknown_key_and_wrong_type_name_the_key(tmp_path):
    (tmp_path / "bad.yaml").write_text("data:\n  bach_size: 4\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*'data.bach_size'"):
        load_config(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match=r"'optim.lr'.*could not be converted"):
        load_config(None, ["optim.lr=fast"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(None, ["optim.lr"])


def test_extends_cycle_and_missing_file(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")


def test_plain_dict_round_trip_and_saved_yaml(tmp_path):
    cfg = load_config(None, ["run.name=x", "data.batch_size=2"])
    d = to_dict(cfg)
    assert isinstance(d, dict) and isinstance(d["data"]["train_sequences"], list)
    assert to_dict(from_dict(d)) == d
    save_config(cfg, tmp_path / "run" / "config.yaml")
    assert to_dict(load_config(tmp_path / "run" / "config.yaml")) == d


def test_every_key_is_documented_and_reference_lists_it():
    rows = reference_rows()
    undocumented = [key for key, _, _, meaning in rows if not meaning]
    assert not undocumented, f"config fields without a trailing '# meaning' comment: {undocumented}"
    md = reference_markdown()
    assert all(f"`{key}`" in md for key, *_ in rows)


def test_config_reference_page_is_up_to_date():
    from dvlo4d.cli.config import REFERENCE_PAGE
    from dvlo4d.config.reference import BEGIN, END
    from tests.helpers.paths import REPO

    page = (REPO / REFERENCE_PAGE).read_text()
    block = page.split(BEGIN, 1)[1].split(END, 1)[0].strip()
    assert block == reference_markdown(), f"run: dvlo4d config --update-reference {REFERENCE_PAGE}"


def test_packaged_configs_are_found_by_name_and_by_path(tmp_path, monkeypatch):
    """``--config demo`` and ``--config conf/experiment/demo.yaml`` from any folder (issue 29)."""
    from dvlo4d.config import EXPERIMENT_DIR, packaged_configs, resolve_config

    monkeypatch.chdir(tmp_path)  # no conf/ here
    configs = packaged_configs()
    for name in ("demo", "tiny", "kitti_paper", "argoverse", "ablation/no_tiu", "no_tiu"):
        assert name in configs, name
    assert resolve_config("demo") == resolve_config("demo.yaml") == EXPERIMENT_DIR / "demo.yaml"
    assert resolve_config("conf/experiment/ablation/no_tiu.yaml") == EXPERIMENT_DIR / "ablation" / "no_tiu.yaml"
    assert resolve_config("/elsewhere/site-packages/conf/experiment/tiny.yaml") == EXPERIMENT_DIR / "tiny.yaml"
    # extends: keeps working inside the package, and by name equals by path
    assert load_config("demo").model.pose_solver == "point_to_plane"
    assert to_dict(load_config("argoverse")) == to_dict(load_config(EXPERIMENT_DIR / "argoverse.yaml"))
    # a file of the current folder wins over a packaged name
    (tmp_path / "mine.yaml").write_text("extends: " + str(EXPERIMENT_DIR / "tiny.yaml") + "\nrun:\n  name: mine\n")
    assert load_config("mine.yaml").run.name == "mine"
    with pytest.raises(ConfigError, match="no packaged config has this name.*demo, kitti_paper, .*tiny"):
        load_config("tinyy")
    # a copy of a packaged config elsewhere: its relative `extends:` falls back to the packaged parent
    (tmp_path / "argo.yaml").write_text((EXPERIMENT_DIR / "argoverse.yaml").read_text())
    assert to_dict(load_config("argo.yaml")) == to_dict(load_config("argoverse"))
    (tmp_path / "orphan.yaml").write_text("extends: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="extends nowhere.yaml, which is neither beside it nor a packaged config"):
        load_config("orphan.yaml")


def test_model_fov_follows_the_data_fov_and_a_mismatch_is_refused():
    from tests.helpers.paths import REPO

    tiny = REPO / "conf" / "experiment" / "tiny.yaml"
    cfg = load_config(tiny, ["data.fov_up_deg=3.5", "data.fov_down_deg=-20.0"])
    assert (cfg.model.fov_up_deg, cfg.model.fov_down_deg) == (3.5, -20.0)  # derived, not the default 2.0
    assert load_config(tiny, ["data.fov_up_deg=3.5", "model.fov_up_deg=3.5"]).model.fov_up_deg == 3.5
    with pytest.raises(ConfigError, match="model.fov_up_deg=2.5 disagrees with data.fov_up_deg=3.5"):
        load_config(tiny, ["data.fov_up_deg=3.5", "model.fov_up_deg=2.5"])
    with pytest.raises(ConfigError, match="model.fov_down_deg"):
        load_config(tiny, ["model.fov_down_deg=-30.0"])
    stored = to_dict(load_config(tiny))
    stored["model"]["fov_down_deg"] = -30.0  # a checkpoint config whose network looked elsewhere
    with pytest.raises(ConfigError, match="checkpoint config: model.fov_down_deg"):
        from_dict(stored)


def test_config_command_lists_and_locates_the_packaged_files(capsys):
    from pathlib import Path

    from dvlo4d import cli
    from dvlo4d.config import EXPERIMENT_DIR, SBATCH_TEMPLATE

    assert cli.main(["config", "--list"]) == 0
    listed = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert {"demo", "tiny", "kitti_paper", "argoverse", "ablation/no_tiu", "slurm"} <= set(listed)
    assert "no_tiu" not in listed  # the bare alias works for --config but is not listed twice
    assert cli.main(["config", "--path"]) == 0 and Path(capsys.readouterr().out.strip()) == SBATCH_TEMPLATE
    assert SBATCH_TEMPLATE.is_file()
    assert cli.main(["config", "--config", "kitti_paper", "--path"]) == 0
    assert Path(capsys.readouterr().out.strip()) == EXPERIMENT_DIR / "kitti_paper.yaml"
