"""``dvlo4d study``: the paper's ablations (Tables VI-VIII) trained side by side with seeds.

Trains every row x seed with the same budget (``--minutes`` of training time or ``--steps``
optimizer steps), scores each run on the validation sequences (decisions) and on the held-out
sequences (the reported table), and writes into ``--out``:

  results.json  one record per finished (row, seed): row, seed, t_rel_mean, r_rel_mean (held-out),
                per-sequence figures, the validation figures, budget, steps, pairs, times
  table.md      per row: mean and spread over seeds, the paired difference to the full model
                (95 % t-interval, sign test) and the paper's relative change beside it
  study.png     t_rel per row and seed; measured against the paper's relative change

Resumable: a finished (row, seed) is never trained again, so the same command continues a study
that was killed or spans several days (rows and seeds may be added; base config, budget and
overrides must stay). A row is a set of key=value overrides (dvlo4d/study/rows.py) put on top of
the base config after the command line's overrides; --list-rows shows them. The base: the demo
recipe on the demo's synthetic world (--data demo, default) or a config's own shards
(--data config, e.g. kitti_paper on a cluster; --emit-slurm writes that as an sbatch array job).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dvlo4d.cli.help import command_parser

EXAMPLES = (
    "dvlo4d study --list-rows",
    "dvlo4d study --rows all --seed 0,1,2 --minutes 10 --out study_demo        # demo recipe, CPU: ~6 h",
    "dvlo4d study --rows table6 --seed 0-4 --steps 2000 --out study_t6",
    "dvlo4d study --rows all --seed 0,1,2 --minutes 10 --out study_demo        # again: resumes",
    "dvlo4d study --report --out study_demo                                      # table and plot only",
    "dvlo4d study --preset tunnel --world tunnel_world --rows full,no_sqf --seed 0-9 --steps 250 --out study_tunnel "
    "data.reverse_prob=0.0 model.solver_prior=head model.photometric_weight=0.3   # docs/ABLATIONS.md",
    "dvlo4d study --diagnose full --interventions none,image_noise --out study_tunnel --world tunnel_world",
    "dvlo4d study --camera-summary docs/camera_world/summary.json --out study_tunnel",
    "dvlo4d study --diagnose full --out study_demo --world demo_world            # test-time interventions",
    "dvlo4d study --config kitti_paper --seed 0,1,2 --steps 186000 --out /shared/study --emit-slurm study.sbatch",
)


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"``, ``"0-4"`` or a mix (``"0-2,7"``)."""
    from dvlo4d.errors import ConfigError

    seeds: list[int] = []
    try:
        for part in [p.strip() for p in text.split(",") if p.strip()]:
            if "-" in part:
                a, b = part.split("-", 1)
                seeds += list(range(int(a), int(b) + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise ConfigError(f"--seed: expected integers like 0,1,2 or 0-4, got {text!r}") from None
    if not seeds:
        raise ConfigError("--seed: no seed given")
    return list(dict.fromkeys(seeds))


def _spec(args: argparse.Namespace, config: str):
    from dvlo4d.study.rows import select_rows
    from dvlo4d.study.runner import Budget, StudySpec

    return StudySpec(
        Path(args.out),
        select_rows(args.rows),
        parse_seeds(args.seeds),
        Budget(args.minutes, args.steps),
        list(args.overrides),
        config,
    )


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.study.rows import describe_rows

    if args.list_rows:
        print(describe_rows())
        return 0
    if args.report:
        from dvlo4d.study.report import write_report
        from dvlo4d.study.results import Results

        data = Results(Path(args.out) / "results.json").load()
        result = write_report(Path(args.out), data)
        print(Path(result["table"]).read_text())
        print(json.dumps({k: result[k] for k in ("results", "table", "png")}, indent=2))
        return 0
    if args.emit_slurm:
        from dvlo4d.study.slurm import write_sbatch

        spec = _spec(args, args.config or "kitti_paper")
        path = write_sbatch(
            spec, args.emit_slurm, time=args.slurm_time, cpus=args.slurm_cpus, parallel=args.slurm_parallel
        )
        print(
            f"wrote {path}: {len(spec.runs())} array tasks (rows {', '.join(r.name for r in spec.rows)} x seeds "
            f"{', '.join(map(str, spec.seeds))}); submit with: sbatch {path}"
        )
        return 0
    from dvlo4d.study.runner import run_study
    from dvlo4d.study.sequences import config_world, demo_world

    progress = not args.no_progress
    if args.diagnose:
        return _diagnose(args, progress)
    if args.camera_summary:
        return _camera_summary(args, progress)
    spec = _spec(args, args.config or "demo")
    if args.data == "demo":
        world = demo_world(args.config, args.world, progress, minutes=spec.budget.minutes or 10.0, preset=args.preset)
    else:
        world = config_world(spec.config, spec.overrides)
    result = run_study(spec, world, progress=progress)
    print(Path(result["table"]).read_text())
    print(json.dumps({k: result.get(k) for k in ("results", "table", "png", "interrupted") if k in result}, indent=2))
    return 0


def _diagnose(args: argparse.Namespace, progress: bool) -> int:
    """``--diagnose``: the finished runs of the study in ``--out`` under test-time interventions,
    on the study's own world (its base config and budget are read from results.json)."""
    from dvlo4d.errors import ConfigError
    from dvlo4d.evaluation.interventions import INTERVENTIONS
    from dvlo4d.study.diagnose import diagnose_study
    from dvlo4d.study.results import Results
    from dvlo4d.study.rows import select_rows
    from dvlo4d.study.sequences import config_world, demo_world

    study = Results(Path(args.out) / "results.json").load()["study"]
    if study is None:
        raise ConfigError(f"{Path(args.out) / 'results.json'}: no study there to diagnose (run the study first)")
    names = [n.strip() for n in args.interventions.split(",") if n.strip()]
    unknown = [n for n in names if n not in INTERVENTIONS]
    if unknown:
        raise ConfigError(f"--interventions: unknown {', '.join(unknown)}; known: {', '.join(INTERVENTIONS)}")
    if study["world"].get("data") == "demo":
        minutes = study["budget"].get("minutes", 10.0)
        preset = study.get("preset") or "tiny"
        world = demo_world(
            None if study["config"] == "demo" else study["config"], args.world, progress, minutes, preset
        )
    else:
        world = config_world(study["config"], study["overrides"])
    rows = [r.name for r in select_rows(args.diagnose)]
    result = diagnose_study(Path(args.out), world, rows, names)
    print(Path(result["table"]).read_text())
    print(json.dumps(result, indent=2))
    return 0 if result["mismatch"] == 0 else 1


def _camera_summary(args: argparse.Namespace, progress: bool) -> int:
    """``--camera-summary FILE``: the record of the study in ``--out`` on the tunnel world."""
    from dvlo4d.runtime.files import json_ready, write_json
    from dvlo4d.study.camera_world import camera_world_summary

    summary = json_ready(camera_world_summary(Path(args.out), progress))
    Path(args.camera_summary).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.camera_summary, summary, indent=2)
    print(json.dumps(summary, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from dvlo4d.study.rows import describe_rows

    p = command_parser(
        sub,
        "study",
        help="the paper's ablations (Tables VI-VIII): rows x seeds, paired to the full model",
        description=__doc__ + "\nrows (name, table, paper t_rel and change, the keys it changes):\n" + describe_rows(),
        examples=EXAMPLES,
    )
    p.add_argument(
        "--rows",
        default="all",
        help="rows: all (the study's), every (aliases too), table6, table7, table8, or names, comma-separated",
    )
    p.add_argument(
        "--seed", dest="seeds", default="0,1,2", help="training seeds (run.seed), one or a list: 0,1,2 or 0-4"
    )
    p.add_argument(
        "--minutes",
        type=float,
        default=None,
        help="budget per run: minutes of training time, scoring not counted (no default: this or --steps)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="budget per run: optimizer steps, a killed run resumes from last.ckpt (no default: this or --minutes)",
    )
    p.add_argument(
        "--config",
        default=None,
        help="base config, path or packaged name (default: demo; kitti_paper with --emit-slurm)",
    )
    p.add_argument(
        "--data",
        choices=("demo", "config"),
        default="demo",
        help="demo: the demo's synthetic world and its held-out sets; config: the config's own shards",
    )
    p.add_argument("--world", default="demo_world", help="folder of the demo world (--data demo), reused across runs")
    p.add_argument(
        "--preset",
        choices=("tiny", "tunnel"),
        default="tiny",
        help="the demo world's synthetic preset (--data demo): tiny (the demo's streets) or tunnel (a road "
        "tunnel, where the LiDAR cannot place the motion along the track; docs/ABLATIONS.md); one per --world",
    )
    p.add_argument(
        "--out",
        default="study_out",
        help="study folder: results.json, table.md, study.png, runs/ (the same --out resumes)",
    )
    p.add_argument("--report", action="store_true", help="only rewrite table.md and study.png from results.json")
    p.add_argument(
        "--camera-summary",
        default=None,
        metavar="FILE",
        help="write the JSON record of the study in --out (full, no_sqf, KISS-ICP on the same held-out "
        "sequences, the image-noise interval of --diagnose full; dvlo4d/study/camera_world.py) instead of training "
        "(default: train)",
    )
    p.add_argument("--list-rows", action="store_true", help="print the rows and their overrides")
    p.add_argument(
        "--emit-slurm",
        default=None,
        metavar="FILE",
        help="write an sbatch array job (one task per row x seed) instead of training (default: train here)",
    )
    p.add_argument("--slurm-time", default="48:00:00", help="--emit-slurm: time limit of each task")
    p.add_argument("--slurm-cpus", type=int, default=8, help="--emit-slurm: CPUs per task")
    p.add_argument("--slurm-parallel", type=int, default=0, help="--emit-slurm: tasks at once (0: no limit)")
    p.add_argument(
        "--diagnose",
        nargs="?",
        const="full",
        default=None,
        metavar="ROWS",
        help="score the finished runs of ROWS (default full) again under test-time interventions: "
        "diagnosis.json and diagnosis.md in --out (default: train)",
    )
    p.add_argument(
        "--interventions",
        default="none,image_noise,memory_reset,finest_pose,coarse_pose",
        help="--diagnose: which interventions, comma-separated (dvlo4d/evaluation/interventions.py)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="dotted key=value overrides for every row, e.g. data.batch_size=4")
    p.set_defaults(func=_run)
