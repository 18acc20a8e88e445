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


def test_kiss_icp_runs_once_per_held_out_sequence_and_is_read_back_from_its_cache(tmp_path, monkeypatch):
    """The summary's KISS-ICP figure is KISS-ICP run on the held-out scans and scored like
    ``dvlo4d evaluate`` scores a trajectory; a second summary reads the cache and runs nothing, a
    new sequence runs that sequence only; a sequence shorter than KITTI's shortest segment (no
    t_rel) is an error naming it, not a NaN in the record."""
    pytest.importorskip("kiss_icp")
    pytest.importorskip("embreex")
    import dvlo4d.evaluation.evaluate as evaluate
    from dvlo4d.data.synth import generate_dataset
    from dvlo4d.evaluation.report import evaluate_method
    from dvlo4d.study.camera_world import kiss_icp_heldout

    root = tmp_path / "kitti"
    generate_dataset(root, preset="tiny", sequences=("20",), frames=150, seed=5)  # ~107 m
    generate_dataset(root, preset="tiny", sequences=("21",), frames=20, seed=6)  # ~14 m
    cache = tmp_path / KISS_CACHE
    got = kiss_icp_heldout(root, ["20"], cache)
    source = evaluate.kitti_source(root, "20")
    est = evaluate.kiss_icp_trajectory(source, 1, source.gt_cam[0])
    want = evaluate_method("KISS-ICP", {"20": (source.gt_cam, est)}).mean_t_rel
    assert got == {"20": pytest.approx(want)} and math.isfinite(want) and want > 0
    assert json.loads(cache.read_text()) == got
    with pytest.raises(ConfigError, match="sequence 21.*100 m"):
        kiss_icp_heldout(root, ["20", "21"], cache)
    assert json.loads(cache.read_text()) == got  # nothing written for 21
    ran: list[str] = []

    def counted(source, *args, **kwargs):
        ran.append(source.sequence)
        return source.gt_cam.copy()  # a perfect trajectory: t_rel 0

    monkeypatch.setattr(evaluate, "kiss_icp_trajectory", counted)
    assert kiss_icp_heldout(root, ["20"], cache) == got and ran == []
    (root / "sequences" / "22").symlink_to(root / "sequences" / "20")
    (root / "poses" / "22.txt").symlink_to(root / "poses" / "20.txt")
    both = kiss_icp_heldout(root, ["22", "20"], cache)
    assert ran == ["22"] and both == {"22": pytest.approx(0.0, abs=1e-6), "20": got["20"]}
