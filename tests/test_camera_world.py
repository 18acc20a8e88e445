"""``dvlo4d study --camera-summary``: the tunnel study's record recomputed from its JSON files, and
a study resumed on a world of another preset refused."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import pytest

from dvlo4d.cli import main
from dvlo4d.errors import ConfigError
from dvlo4d.study.camera_world import KISS_CACHE
from dvlo4d.study.diagnose import diagnosis_results
from dvlo4d.study.results import Results

T975_DF2 = 4.302652729911275  # Student t, 97.5 % quantile, 2 degrees of freedom

FULL = {0: 10.0, 1: 12.0, 2: 11.0}
NO_SQF = {0: 30.0, 1: 26.0, 2: 35.0, 3: 31.0}  # seed 3 has no full run: left out of the means
NOISE = {0: 25.0, 1: 20.0, 2: 29.0}
KISS = {"20": 97.0, "21": 99.5}


def _meta(preset: str = "tunnel") -> dict:
    world = {"data": "demo", "preset": preset, "world": "/nowhere", "validation": ["32", "33"]}
    return {
        "config": "demo",
        "budget": {"minutes": 5.0},
        "overrides": [],
        "preset": preset,
        "world": world | {"heldout": ["20", "21"]},
    }


def _study(out: Path) -> None:
    results = Results(out / "results.json")
    results.begin(_meta())
    for row, values in (("full", FULL), ("no_sqf", NO_SQF), ("fusion_cnn", {0: 14.0})):
        for seed, t in values.items():
            results.append({"row": row, "seed": seed, "t_rel_mean": t})
    diag = diagnosis_results(out)
    diag.begin(_meta())
    for name, values in (("none", FULL), ("image_noise", NOISE)):
        for seed, t in values.items():
            diag.append({"row": "full", "seed": seed, "intervention": name, "t_rel_mean": t})
    (out / KISS_CACHE).write_text(json.dumps(KISS))


def test_summary_holds_the_means_kiss_icp_and_the_paired_interval(tmp_path, capsys):
    _study(tmp_path)
    target = tmp_path / "docs" / "summary.json"
    assert main(["study", "--camera-summary", str(target), "--out", str(tmp_path)]) == 0
    got = json.loads(target.read_text())
    assert got["seeds"] == 3 and got["seed_list"] == [0, 1, 2]
    assert got["full_t_rel_mean"] == pytest.approx(11.0)
    assert got["no_sqf_t_rel_mean"] == pytest.approx((30.0 + 26.0 + 35.0) / 3)
    assert got["kiss_icp_t_rel_mean"] == pytest.approx(98.25) and got["kiss_icp_t_rel"] == KISS
    diffs = [NOISE[s] - FULL[s] for s in (0, 1, 2)]
    half = T975_DF2 * statistics.stdev(diffs) / math.sqrt(3)
    lo, hi = got["image_noise_delta_ci"]
    # the project's t table is printed to 3 decimals (4.303)
    assert (lo + hi) / 2 == pytest.approx(statistics.mean(diffs)) and (hi - lo) / 2 == pytest.approx(half, rel=1e-3)
    assert got["rows"]["fusion_cnn"] == {"seeds": [0], "t_rel_mean": 14.0}
    assert got["preset"] == "tunnel" and got["heldout_sequences"] == ["20", "21"]


def test_summary_without_both_rows_or_a_study_is_an_error(tmp_path, capsys):
    args = ["study", "--camera-summary", str(tmp_path / "s.json"), "--out", str(tmp_path)]
    assert main(args) == 2 and "no study there" in capsys.readouterr().err
    results = Results(tmp_path / "results.json")
    results.begin(_meta())
    results.append({"row": "full", "seed": 0, "t_rel_mean": 1.0})
    assert main(args) == 2 and "full and no_sqf" in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


def test_a_study_resumed_on_another_preset_is_refused(tmp_path):
    """The preset is part of what a resumed study must keep; a study stored before presets could
    be chosen (no ``preset`` key) resumes as before."""
    results = Results(tmp_path / "results.json")
    results.begin(_meta("tunnel"))
    with pytest.raises(ConfigError, match="preset"):
        results.begin(_meta("tiny"))
    legacy = Results(tmp_path / "old" / "results.json")
    old = _meta("tiny")
    del old["preset"]
    legacy.begin(old)
    legacy.begin(_meta("tiny"))
