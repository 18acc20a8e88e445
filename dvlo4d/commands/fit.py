"""``dvlo4d fit --config conf/experiment/X.yaml [key=value ...]``: train (and resume) a model."""
from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.config import load_config
    from dvlo4d.train import fit, run_dir

    cfg = load_config(args.config, args.overrides)
    trainer, _ = fit(cfg)
    if trainer.is_global_zero:
        print(f"run directory: {run_dir(cfg)}  (tensorboard --logdir {run_dir(cfg)})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="train a model (DDP, resume, SLURM)", description=__doc__)
    p.add_argument("--config", required=True, help="experiment YAML, e.g. conf/experiment/tiny.yaml")
    p.add_argument("overrides", nargs="*", help="dotted key=value overrides, e.g. trainer.devices=4 run.ckpt_path=last")
    p.set_defaults(func=_run)
