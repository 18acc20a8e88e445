"""``dvlo4d fit --config conf/experiment/X.yaml [key=value ...]``: train (and resume) a model."""
from __future__ import annotations

import argparse

from dvlo4d.cli_help import command_parser


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.config import load_config
    from dvlo4d.training.train import fit, run_dir

    cfg = load_config(args.config, args.overrides)
    trainer, _ = fit(cfg)
    if trainer.is_global_zero:
        print(f"run directory: {run_dir(cfg)}  (tensorboard --logdir {run_dir(cfg)})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(sub, "fit", help="train a model (DDP, resume, SLURM)", description=__doc__, examples=(
        "dvlo4d fit --config conf/experiment/tiny.yaml                       # CPU, minutes",
        "dvlo4d fit --config conf/experiment/tiny.yaml run.ckpt_path=last    # resume (or start fresh)",
        "dvlo4d fit --config conf/experiment/kitti_paper.yaml trainer.devices=4 trainer.strategy=ddp",
    ))
    p.add_argument("--config", required=True, help="experiment YAML, e.g. conf/experiment/tiny.yaml")
    p.add_argument("overrides", nargs="*", help="dotted key=value overrides, e.g. trainer.devices=4 run.ckpt_path=last")
    p.set_defaults(func=_run)
