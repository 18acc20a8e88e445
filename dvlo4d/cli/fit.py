"""``dvlo4d fit --config NAME|FILE [key=value ...]``: train (and resume) a model.

``--config`` is an experiment YAML or a packaged config's name (``tiny``, ``demo``,
``kitti_paper``; ``dvlo4d config --list``). The shard sets the config names are checked before
the Trainer is built, so a missing set says at once how to write it."""

from __future__ import annotations

import argparse
from pathlib import Path

from dvlo4d.cli.help import add_shared_run_flags, command_parser, run_flag_overrides

EXAMPLES = (
    "dvlo4d fit --config tiny                                  # CPU, minutes (shards: see below)",
    "dvlo4d fit --config tiny run.ckpt_path=last               # resume (or start fresh)",
    "dvlo4d fit --config kitti_paper trainer.devices=4 trainer.strategy=ddp",
    "dvlo4d fit --config conf/experiment/tiny.yaml trainer.max_epochs=1",
)
SHARDS_FIRST = (  # the shards tiny.yaml reads, from a synthetic world
    "dvlo4d synth --out data/synth --preset tiny --sequences 00-03,08-09 --frames 300",
    "dvlo4d shards --kitti-root data/synth --sequences 00-03 --out shards/synth_tiny_train --clip-len 8",
    "dvlo4d shards --kitti-root data/synth --sequences 08-09 --out shards/synth_tiny_val --clip-len 8 --kind sequences",
)


def compact_sequences(ids: list[str]) -> str:
    """``["00", "01", "02", "08"]`` -> ``"00-02,08"`` (what ``--sequences`` reads)."""
    out: list[str] = []
    run: list[str] = []
    for s in list(ids) + [None]:  # type: ignore[list-item]
        if (
            s is not None
            and run
            and s.isdigit()
            and run[-1].isdigit()
            and int(s) == int(run[-1]) + 1
            and len(s) == len(run[-1])
        ):
            run.append(s)
            continue
        if run:
            out.append(run[0] if len(run) == 1 else f"{run[0]}-{run[-1]}")
        run = [s] if s is not None else []
    return ",".join(out)


def check_shard_sets(cfg) -> None:
    """A local training or validation shard set without ``manifest.json``: a DataFormatError
    that gives the ``dvlo4d shards`` command writing it (and ``dvlo4d synth`` for a world)."""
    from dvlo4d.data.remote import is_remote
    from dvlo4d.data.shards import MANIFEST, PARTIAL_MANIFEST
    from dvlo4d.errors import DataFormatError

    d = cfg.data
    wanted = [("train_shards", list(d.train_sequences), "clips")]
    if list(d.val_sequences) and cfg.trainer.limit_val_batches not in (0, 0.0):
        wanted.append(("val_shards", list(d.val_sequences), "sequences"))
    all_sequences = compact_sequences(sorted({s for _, seqs, _ in wanted for s in seqs}))
    for key, sequences, kind in wanted:
        spec = str(getattr(d, key))
        if is_remote(spec):
            continue  # probed by the datamodule (HEAD requests), with its own messages
        root = Path(spec)
        if (root / MANIFEST).is_file():
            continue
        if (root / PARTIAL_MANIFEST).is_file():
            raise DataFormatError(root, "writing these shards was interrupted: re-run the same `dvlo4d shards` command")
        clip_len = int(d.clip_len) * int(d.frame_step)
        command = (
            f"dvlo4d shards --kitti-root DATA --sequences {compact_sequences(sequences)} --out {spec} "
            f"--clip-len {clip_len}" + (" --kind sequences" if kind == "sequences" else "")
        )
        raise DataFormatError(
            root,
            (
                f"no shard set here (no {MANIFEST}), and data.{key} of this config names it. Write it with:\n"
                f"  {command}\n"
                f"where DATA is a KITTI odometry folder; none at hand? a synthetic one in the same layout first:\n"
                f"  dvlo4d synth --out data/synth --preset tiny --sequences {all_sequences} --frames 300   "
                f"(then DATA = data/synth)\n"
                f"or point data.{key}=... at shards you already have"
            ),
        )


def _run(args: argparse.Namespace) -> int:
    from dvlo4d.config import load_config
    from dvlo4d.errors import ConfigError

    if not args.config:
        raise ConfigError(
            "no --config: name an experiment (dvlo4d config --list shows the packaged ones), e.g.\n  "
            + "\n  ".join(EXAMPLES[:3])
            + "\nthe tiny config trains on synthetic shards; write them first with:\n  "
            + "\n  ".join(SHARDS_FIRST)
        )
    cfg = load_config(args.config, [*args.overrides, *run_flag_overrides(args)])
    check_shard_sets(cfg)  # before any Lightning output
    from dvlo4d.training.train import fit, run_dir

    trainer, _ = fit(cfg)
    if trainer.is_global_zero:
        print(f"run directory: {run_dir(cfg)}  (tensorboard --logdir {cfg.run.root}: every run by its name)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(
        sub, "fit", help="train a model (DDP, resume, SLURM)", description=__doc__, examples=(*EXAMPLES, *SHARDS_FIRST)
    )
    p.add_argument(
        "--config",
        default=None,
        help="experiment YAML or packaged config name: tiny, demo, kitti_paper, argoverse, ablation/no_tiu "
        "(required, no default; dvlo4d config --list)",
    )
    add_shared_run_flags(p)
    p.add_argument("overrides", nargs="*", help="dotted key=value overrides, e.g. trainer.devices=4 run.ckpt_path=last")
    p.set_defaults(func=_run)
