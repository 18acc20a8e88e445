"""The network's figures of :mod:`dvlo4d.benchmarks.gpu_figures` from the existing benchmarks,
each in a child ``dvlo4d bench``: ``bench model`` at each batch size and precision (training ms
per sub-clip step and peak memory, online inference ms per pair) gathered into one table, and
``bench grouping`` on the device."""

from __future__ import annotations

import argparse
from typing import Any

from dvlo4d.benchmarks.gpu_figures.child import dvlo4d, json_of


def precision_option() -> bool:
    """Whether ``dvlo4d bench model`` takes ``--precision`` (another option may be missing in old trees)."""
    status, out, _ = dvlo4d(["bench", "model", "--help"], 120)
    return status == 0 and "--precision" in out


def part_model(args: argparse.Namespace) -> dict:
    """bench model per precision (all batch sizes in one call; per batch size when that call fails)."""
    has_precision = precision_option()
    precisions = args.precision if has_precision else ["32-true"]
    result: dict[str, Any] = {"precision_option": has_precision, "runs": []}
    base = [
        "bench",
        "model",
        "--config",
        args.config,
        "--device",
        args.device,
        "--checkpointing",
        "off",
        "--iters",
        str(args.iters),
        "--warmup",
        str(args.warmup),
        "--frames",
        str(args.infer_frames),
        "--threads",
        str(args.threads),
        *args.overrides,
    ]
    for precision in precisions:
        flag = ["--precision", precision] if has_precision else []
        status, out, err = dvlo4d([*base, *flag, "--batch-size", *map(str, args.batch_sizes)], args.part_timeout)
        attempts = [(args.batch_sizes, status, out, err)]
        if status != 0 and len(args.batch_sizes) > 1:  # e.g. the largest batch ran out of memory
            attempts = [
                ([b], *dvlo4d([*base, *flag, "--batch-size", str(b)], args.part_timeout)) for b in args.batch_sizes
            ]
        for batches, status, out, err in attempts:
            run = {"precision": precision, "batch_sizes": batches, "status": status}
            if status == 0:
                run["result"] = json_of(out)
            else:
                run["error"] = err.strip().splitlines()[-1] if err.strip() else f"exit {status}"
            result["runs"].append(run)
    result["table"] = _model_table(result["runs"])
    return result


def _model_table(runs: list[dict]) -> list[dict]:
    """One row per (precision, batch) without activation checkpointing: ms per sub-clip step,
    peak MB and the online inference ms per pair of the same call."""
    rows = []
    for run in runs:
        res = run.get("result")
        if not res:
            rows.append({"precision": run["precision"], "batch_size": run["batch_sizes"], "error": run.get("error")})
            continue
        for entry in res.get("training", []):
            if entry.get("activation_checkpointing"):
                continue
            for r in entry.get("runs", []):
                rows.append(
                    {
                        "precision": entry.get("precision", run["precision"]),
                        "batch_size": r.get("batch"),
                        "train_ms_per_sub_clip": r.get("train_ms_per_sub_clip"),
                        "train_peak_mb": r.get("train_peak_mb"),
                        "infer_ms_per_pair": res.get("infer_ms_per_pair"),
                    }
                )
    return rows


def part_grouping(args: argparse.Namespace) -> dict:
    status, out, err = dvlo4d(
        [
            "bench",
            "grouping",
            "--config",
            args.config,
            "--device",
            args.device,
            "--iters",
            "10",
            "--threads",
            str(args.threads),
            *args.overrides,
        ],
        args.part_timeout,
    )
    return json_of(out) if status == 0 else {"status": status, "error": err.strip()[-500:]}
