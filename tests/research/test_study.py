"""``dvlo4d study``: a 2-row x 2-seed study trained end to end on the tiny world, killed after its
first run and resumed without training anything twice; the table's paired statistics
recomputed from the results JSON alone; the SLURM array job run under a fake ``srun``."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
from pathlib import Path

import pytest
import torch

import dvlo4d
from dvlo4d.cli import build_parser, main
from dvlo4d.config import load_config
from dvlo4d.errors import ConfigError
from dvlo4d.study import report as study_report
from dvlo4d.study.results import Results
from dvlo4d.study.rows import BY_NAME, select_rows
from dvlo4d.study.runner import Budget, StudyInterrupted, StudySpec, World, run_study, train_and_score
from tests.helpers.paths import REPO
from tests.helpers.study_world import tiny_study_world

TINY = REPO / "conf" / "experiment" / "tiny.yaml"


class Killed(Exception):
    pass


@pytest.mark.slow
def test_study_end_to_end_killed_after_the_first_run_and_resumed(tiny_world, tmp_path, one_thread):
    out = tmp_path / "study"
    spec = StudySpec(out, select_rows("full,no_tiu"), [0, 1], Budget(steps=2), ["data.batch_size=1"], "tiny")
    world = tiny_study_world(tiny_world, tmp_path)
    trained: list[tuple[str, int]] = []

    def counting(spec, world, row, seed, progress=False):
        trained.append((row.name, seed))
        return train_and_score(spec, world, row, seed, progress=progress)

    def kill(record):
        raise Killed(record["row"])

    with pytest.raises(Killed):
        run_study(spec, world, after_run=kill, train=counting)
    data = json.loads((out / "results.json").read_text())
    assert trained == [("full", 0)] and [(r["row"], r["seed"]) for r in data["records"]] == [("full", 0)]
    first = data["records"][0]
    assert (out / "table.md").is_file()  # written after every record

    result = run_study(spec, world, train=counting)  # resume: the three others, never full/0 again
    assert trained == [("full", 0), ("no_tiu", 0), ("full", 1), ("no_tiu", 1)]
    assert run_study(spec, world, train=counting)["table"] == str(out / "table.md")  # all done: nothing trained
    assert len(trained) == 4

    data = json.loads((out / "results.json").read_text())
    records = data["records"]
    assert sorted((r["row"], r["seed"]) for r in records) == [("full", 0), ("full", 1), ("no_tiu", 0), ("no_tiu", 1)]
    assert records[0] == first  # the finished run was not touched
    for r in records:
        assert {"row", "seed", "t_rel_mean", "r_rel_mean", "budget", "steps", "validation", "pairs_seen"} <= set(r)
        assert r["budget"] == {"steps": 2} and r["steps"] >= 2 and r["pairs_seen"] > 0
        assert r["resumed_at_step"] == 0  # each run trained in one start
        assert r["code"]["version"] == dvlo4d.__version__ and r["code"]["torch"] == torch.__version__
        assert r["code"]["commit"] is None or len(r["code"]["commit"]) == 40  # a git checkout: its commit
        assert set(r["t_rel"]) == {"08"} and "t_rel_mean" in r["validation"]
    assert data["study"]["budget"] == {"steps": 2} and data["study"]["overrides"] == ["data.batch_size=1"]
    no_tiu = next(r for r in records if r["row"] == "no_tiu")
    assert "model.use_tiu=false" in no_tiu["overrides"]
    trained_cfg = load_config(Path(no_tiu["run_dir"]) / "config.yaml")  # what the run really trained
    assert trained_cfg.model.use_tiu is False and trained_cfg.data.batch_size == 1 and trained_cfg.run.seed == 0
    assert (out / "study.png").stat().st_size > 5_000
    assert [s["row"] for s in result["rows"]] == ["full", "no_tiu"]
    _check_table_against_json(out)

    # the same folder with another budget is refused rather than mixed
    other = StudySpec(out, spec.rows, [2], Budget(steps=3), spec.overrides, "tiny")
    with pytest.raises(ConfigError, match="budget"):
        run_study(other, world, train=counting)


def test_a_run_killed_part_way_is_trained_again_and_seeds_can_be_added(tmp_path):
    """Without training (a stand-in for train_and_score): a run that dies is not recorded and is
    the first one trained on resume; a run stopped by a signal ends the study unrecorded; a
    later call with more seeds trains only the new ones."""
    calls: list[tuple[str, int]] = []
    fail: dict[int, type] = {}

    def fake(spec, world, row, seed, progress=False):
        calls.append((row.name, seed))
        if len(calls) in fail:
            raise fail[len(calls)]("stopped")
        return {
            "row": row.name,
            "seed": seed,
            "t_rel_mean": 10.0 + seed + (row.name == "no_sqf"),
            "r_rel_mean": 1.0,
            "steps": 5,
            "train_s": 60.0,
            "budget": spec.budget.as_dict(),
            "validation": {},
        }

    world = World(lambda overrides: None, None, None, {"data": "none"})
    spec = StudySpec(tmp_path, select_rows("no_sqf,full"), [0, 1], Budget(minutes=1.0), [], "demo")
    fail[2] = Killed
    with pytest.raises(Killed):
        run_study(spec, world, train=fake)
    fail.clear()
    fail[4] = StudyInterrupted  # a signal during ("full", 1)
    assert "interrupted" in run_study(spec, world, train=fake)
    assert calls == [("full", 0), ("no_sqf", 0), ("no_sqf", 0), ("full", 1)]
    fail.clear()
    run_study(spec, world, train=fake)
    more = StudySpec(tmp_path, spec.rows, [0, 1, 2], spec.budget, [], "demo")
    out = run_study(more, world, train=fake)
    assert calls[4:] == [("full", 1), ("no_sqf", 1), ("full", 2), ("no_sqf", 2)]
    records = json.loads((tmp_path / "results.json").read_text())["records"]
    assert len(records) == 6 and len({(r["row"], r["seed"]) for r in records}) == 6
    paired = next(r for r in out["rows"] if r["row"] == "no_sqf")["paired_t_rel"]
    assert paired["diffs"] == [1.0, 1.0, 1.0] and paired["sign_p"] == 0.25


def _t975(df: int) -> float:
    return {1: 12.7062, 2: 4.3027, 3: 3.1824, 4: 2.7764, 5: 2.5706}[df]


def _check_table_against_json(out: Path) -> None:
    """Recompute every row's paired difference to full from results.json (numbers only) and find
    them in table.md."""
    data = json.loads((out / "results.json").read_text())
    table = (out / "table.md").read_text().split("### validation")[0]
    t = {(r["row"], r["seed"]): r["t_rel_mean"] for r in data["records"]}
    for row in {r["row"] for r in data["records"]} - {"full"}:
        seeds = sorted(
            s for (n, s) in t if n == row and ("full", s) in t and t[(n, s)] is not None and t[("full", s)] is not None
        )
        line = next(line for line in table.splitlines() if line.startswith(f"| {row} |"))
        if not seeds:
            assert "no finite pair" in line
            continue
        d = [t[(row, s)] - t[("full", s)] for s in seeds]
        mean = sum(d) / len(d)
        assert f"{mean:+.3f}" in line, (line, mean)
        assert ", ".join(f"s{s}: {x:+.2f}" for s, x in zip(seeds, d)) in line, line  # each seed's difference
        rel = mean / (sum(t[("full", s)] for s in seeds) / len(seeds))
        assert f"{rel:+.1%}" in line
        if len(d) > 1:
            sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1))
            half = _t975(len(d) - 1) * sd / math.sqrt(len(d))
            assert f"[{mean - half:+.3f}, {mean + half:+.3f}]" in line, line
            word = "worse" if mean - half > 0 else "better" if mean + half < 0 else "no measurable effect"
            assert f"| {word} |" in line, line
        else:
            assert "| too few seeds |" in line, line
        worse, better = sum(x > 0 for x in d), sum(x < 0 for x in d)
        n = worse + better
        p = min(1.0, 2 * sum(math.comb(n, k) for k in range(min(worse, better) + 1)) / 2**n) if n else 1.0
        assert f"{p:.3f} ({worse}/{len(d)})" in line


def test_table_recomputed_from_the_json(tmp_path):
    """A results file with known numbers (a missing seed, a NaN) -> the same table from the JSON."""
    full = {0: 10.0, 1: 12.0, 2: 11.0, 3: 9.5, 4: 10.5}
    rows = {
        "no_sqf": {0: 12.0, 1: 13.5, 2: 13.0, 3: 9.0, 4: 12.5},
        "no_tiu": {0: 11.0, 2: 10.0, 3: float("nan")},
        "fusion_cnn": {1: 12.5},
    }
    results = Results(tmp_path / "results.json")
    results.begin({"config": "demo", "budget": {"minutes": 1.0}, "overrides": []})
    for name, values in {"full": full, **rows}.items():
        for seed, v in values.items():
            assert results.append(
                {
                    "row": name,
                    "seed": seed,
                    "t_rel_mean": v,
                    "r_rel_mean": v / 10,
                    "steps": 7,
                    "budget": {"minutes": 1.0},
                    "validation": {"t_rel_mean": v + 1, "r_rel_mean": 1.0},
                }
            )
    assert not results.append({"row": "full", "seed": 0, "t_rel_mean": 0.0})  # a (row, seed) is kept once
    out = study_report.write_report(tmp_path, results.load(), ["full", "no_sqf", "no_tiu", "fusion_cnn"])
    _check_table_against_json(tmp_path)
    by = {s["row"]: s for s in out["rows"]}
    assert by["no_sqf"]["paired_t_rel"]["positive"] == 4 and by["no_sqf"]["paired_t_rel"]["seeds"] == [0, 1, 2, 3, 4]
    assert by["no_tiu"]["paired_t_rel"]["seeds"] == [0, 2]  # the NaN seed is left out of the pairs
    assert by["no_sqf"]["paper_change"] == pytest.approx(0.98 / 0.73 - 1)
    assert "+34.2%" in next(line for line in Path(out["table"]).read_text().splitlines() if "| no_sqf |" in line)
    assert by["fusion_cnn"]["paired_t_rel"]["ci_low"] is None or math.isnan(by["fusion_cnn"]["paired_t_rel"]["ci_low"])
    assert Path(out["png"]).stat().st_size > 5_000


def test_help_names_rows_seeds_budget_config_resume_and_slurm(capsys):
    with pytest.raises(SystemExit):
        main(["study", "--help"])
    text = capsys.readouterr().out
    for word in (
        "--rows",
        "--seed",
        "--minutes",
        "--steps",
        "--config",
        "--emit-slurm",
        "resum",
        "no_sqf",
        "fusion_clustering",
        "ts3_th45",
        "+34%",
    ):
        assert word in text, word


def test_seeds_and_rows_parse():
    from dvlo4d.cli.study import parse_seeds

    assert parse_seeds("0-2,7") == [0, 1, 2, 7] and parse_seeds("3") == [3]
    with pytest.raises(ConfigError):
        parse_seeds("a")
    assert [r.name for r in select_rows("no_tiu,full")] == ["full", "no_tiu"]
    assert [r.name for r in select_rows("no_tiu")] == ["no_tiu"]  # an array task trains its row only
    assert {r.name for r in select_rows("all")} == {r.name for r in BY_NAME.values() if r.in_study}
    assert [r.name for r in select_rows("table6")] == ["full", "no_sqf", "no_tiu", "no_cal"]
    with pytest.raises(ConfigError, match="unknown row"):
        select_rows("no_such_row")
    with pytest.raises(ConfigError, match="--minutes M or --steps N"):
        Budget()


FAKE_SRUN = r"""#!/usr/bin/env bash
# fake srun: records its command, one argument a line
printf '%s\n' "$@" > "$FAKE_SLURM_DIR/srun.args"
"""


def test_emit_slurm_array_job_runs_one_row_and_seed_per_task(tmp_path, capsys):
    script = tmp_path / "study.sbatch"
    assert (
        main(
            [
                "study",
                "--rows",
                "table6",
                "--seed",
                "0,1",
                "--steps",
                "186000",
                "--out",
                str(tmp_path / "s"),
                "--emit-slurm",
                str(script),
                "trainer.precision=bf16-mixed",
            ]
        )
        == 0
    )
    text = script.read_text()
    assert "--array=0-7" in text and "kitti_paper" in text
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "srun").write_text(FAKE_SRUN)
    (fake / "srun").chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update(
        PATH=os.pathsep.join([str(fake), env["PATH"]]),
        FAKE_SLURM_DIR=str(tmp_path),
        SLURM_JOB_ID="4242",
        SLURM_CPUS_PER_TASK="4",
    )
    seen = []
    for task in range(8):
        subprocess.run(["bash", str(script)], env={**env, "SLURM_ARRAY_TASK_ID": str(task)}, check=True, timeout=60)
        args = (tmp_path / "srun.args").read_text().splitlines()
        assert args[:2] == ["dvlo4d", "study"]
        ns = build_parser().parse_args(args[1:])
        assert ns.config == "kitti_paper" and ns.data == "config" and ns.steps == 186000 and ns.emit_slurm is None
        assert ns.overrides == ["data.num_workers=3", "trainer.precision=bf16-mixed"]  # the user's last: they win
        rows, seeds = select_rows(ns.rows), [int(s) for s in ns.seeds.split(",")]
        assert len(rows) == 1 and len(seeds) == 1
        seen.append((rows[0].name, seeds[0]))
    assert seen == [(r, s) for s in (0, 1) for r in ("full", "no_sqf", "no_tiu", "no_cal")]
    bad = subprocess.run(
        ["bash", str(script)], env={**env, "SLURM_ARRAY_TASK_ID": "8"}, capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2 and "8 tasks" in bad.stderr
    assert re.search(r"sbatch --dependency=afterany:\$jobid --wrap \"dvlo4d study --report", text)


def _probe(forward: float, identical: float, reversed_: float, corr: float) -> dict:
    """A PairProbe dict with the forward figures given and the yaw figures of a registering run."""
    return {
        "pairs": 120,
        "true_forward": 0.75,
        "forward": forward,
        "reversed_forward": reversed_,
        "identical_translation": identical,
        "forward_corr": corr,
        "true_yaw_std": 0.4,
        "yaw_std": 0.4,
        "yaw_corr": 0.99,
        "reversed_yaw_corr": 0.99,
        "identical_yaw": 0.01,
    }


def test_the_probe_table_tells_a_speed_prior_from_a_measurement(tmp_path):
    """Two runs that register (reversed pairs backwards, identical pairs still) and one that
    guesses a constant speed (identical pairs move as far as real ones): the table's means, SDs
    and counts against the numbers given; a NaN correlation is left out of the mean, not the counts."""
    results = Results(tmp_path / "results.json")
    results.begin({"config": "demo", "budget": {"steps": 10}, "overrides": []})
    probes = {
        ("full", 0): _probe(0.74, 0.05, -0.70, 0.9),
        ("full", 1): _probe(0.76, 0.10, -0.72, 0.7),
        ("full", 2): _probe(0.95, 0.90, +0.88, float("nan")),
        ("no_sqf", 0): _probe(0.90, 0.85, +0.80, 0.1),
    }
    for (row, seed), probe in probes.items():
        assert results.append(
            {"row": row, "seed": seed, "t_rel_mean": 10.0, "r_rel_mean": 1.0, "steps": 10, "probe": probe}
        )
    assert results.append({"row": "no_tiu", "seed": 0, "t_rel_mean": 10.0, "r_rel_mean": 1.0, "steps": 10})  # no probe
    out = study_report.write_report(tmp_path, results.load(), ["full", "no_sqf"])
    by = {s["row"]: s for s in out["probes"]}
    assert set(by) == {"full", "no_sqf"}  # a row without probed runs has no line
    full = by["full"]
    assert full["seeds"] == 3 and full["registering"] == 2
    assert full["forward_corr_mean"] == pytest.approx(0.8)
    assert full["forward_corr_sd"] == pytest.approx(math.sqrt(0.02))  # sample SD of 0.9 and 0.7
    assert full["identical_translation"] == pytest.approx(1.05 / 3)
    assert full["reversed_forward"] == pytest.approx((-0.70 - 0.72 + 0.88) / 3)
    assert by["no_sqf"]["registering"] == 0
    line = next(x for x in Path(out["table"]).read_text().splitlines() if x.startswith("| full | 3 |"))
    assert "0.80 ± 0.14" in line and "| 2/3 |" in line and "| -0.18 |" in line
