"""The training run of ``dvlo4d bench registration`` (no ``--compare``, no ``--probe``): one
curve per ``--kind`` in the chosen world, all scored on the same fixed validation batches;
``<out>/registration.json`` is rewritten whenever a curve saves its state (``"complete": false``)
and at the end, then ``<out>/registration.png`` is drawn."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from dvlo4d.benchmarks.registration.curve import registration_curve
from dvlo4d.benchmarks.registration.curve_data import load_world, parse_validation
from dvlo4d.benchmarks.registration.pairs import validation_batches
from dvlo4d.benchmarks.registration.plot import plot
from dvlo4d.benchmarks.registration.results import NAME, write_result


def train_curves(args: argparse.Namespace) -> dict:
    """The curves of ``args.kind`` (the options of ``dvlo4d bench registration``), as written to
    ``registration.json``, and the path of the plot under ``png``."""
    import torch

    out = Path(args.out)
    cfg, train, val, config = load_world(args)
    t0 = time.perf_counter()
    real = {"real": validation_batches("real", val, cfg, args.validation_pairs)}  # built once, shared by every curve
    moved = (
        {"moved": validation_batches("moved", val, cfg, args.validation_pairs), **real}
        if "moved" in args.kind
        else real
    )
    validation_sequence = list(parse_validation(args.validation_sequences)) if args.preset == "kitti" else "32"
    result = {
        "benchmark": NAME,
        "config": str(config),
        "overrides": list(args.overrides),
        "seed": args.seed,
        "preset": args.preset,
        "world": str(args.world),
        "train_sequences": list(args.train_sequences) if args.preset == "kitti" else None,
        "batch_size": int(cfg.data.batch_size),
        "validation_sequence": validation_sequence,
        "validation_pairs": args.validation_pairs,
        "steps": args.steps,
        "torch_threads": torch.get_num_threads(),
        "wall_s": None,
        "curves": {},
    }
    out.mkdir(parents=True, exist_ok=True)

    def write(partial: bool) -> dict:
        result["wall_s"] = round(time.perf_counter() - t0, 1)
        result["complete"] = not partial
        return write_result(out / "registration.json", result)

    meta = {
        "config": str(config),
        "overrides": list(args.overrides),
        "preset": args.preset,
        "train_sequences": list(args.train_sequences) if args.preset == "kitti" else None,
        "world": str(Path(args.world).resolve()),
        "validation_pairs": args.validation_pairs,
        "validation_sequences": validation_sequence,
    }
    for kind in args.kind:

        def on_save(points: list[dict], kind: str = kind) -> None:
            result["curves"][kind] = points
            write(partial=True)

        result["curves"][kind] = registration_curve(
            cfg,
            kind,
            train,
            moved if kind == "moved" else real,
            args.steps,
            args.every,
            args.seed,
            state_path=out / f"state_{kind}.pt",
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
            meta=meta,
            on_save=on_save,
        )
    strict = write(partial=False)
    return strict | {"png": str(plot(result["curves"], out / "registration.png"))}
