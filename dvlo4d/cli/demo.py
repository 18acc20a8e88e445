"""``dvlo4d demo``: synthetic world -> shards -> CPU training -> evaluation, in minutes."""

from __future__ import annotations

import argparse

from dvlo4d.cli.help import command_parser


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.demo import run_demo

    summary = run_demo(
        args.out,
        minutes=args.minutes,
        seed=args.seed,
        retrain=args.retrain,
        overrides=args.overrides,
        progress=not args.no_progress,
        whole_process=True,
    )
    return 0 if summary["passed"] or not args.strict else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(
        sub,
        "demo",
        help="run the whole pipeline on the synthetic world (CPU, minutes)",
        description=__doc__,
        examples=(
            "dvlo4d demo                                  # 10 minutes into demo_out/",
            "dvlo4d demo --out demo_60 --minutes 60",
            "dvlo4d demo --retrain data.batch_size=4      # train again with an override",
        ),
    )
    p.add_argument("--out", default="demo_out", help="output folder (reused on re-runs)")
    p.add_argument(
        "--minutes",
        type=float,
        default=10.0,
        help="time budget of the whole run in minutes: it ends within "
        "it plus max(1 min, 10 %%), or refuses at once saying what does not fit; the plan follows the "
        "speed it measures (a busy machine shortens held-out points, training and the final "
        "evaluation) and the last line says what it changed, or by how much and why it ran over",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the world and of training")
    p.add_argument("--retrain", action="store_true", help="train again even if a finished run exists")
    p.add_argument("--strict", action="store_true", help="exit 1 if t_rel misses the 1/5-of-mean-velocity target")
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bars (plain progress lines where the output is not a terminal, and for training)",
    )
    p.add_argument("overrides", nargs="*", help="config overrides for training, e.g. data.batch_size=4")
    p.set_defaults(func=_run)
