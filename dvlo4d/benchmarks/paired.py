"""``dvlo4d bench paired``: the same steps of two (or more) checkouts of dvlo4d, side by side in one
process, alternated iteration by iteration, and their paired ratios.

A speed-up measured by two separate runs is at the mercy of the machine: on a shared or
throttled CPU two identical runs differ by 10-30 %. Here each ``--tree NAME=PATH`` (a checkout's
root, the first one the baseline) is imported in turn (``sys.modules`` swapped, so each keeps
its own code), builds the config's network (``PATH/CONFIG`` unless CONFIG is absolute) on
:func:`dvlo4d.benchmarks.model.synthetic_frames` inputs, and then, iteration by iteration, every
tree runs

* ``train_ms``: one training sub-clip step of ``--batch-size`` clips (bench model's
  ``sub_clip_step``: every frame encoded once, T_s pairs, backward, Adam);
* ``infer_ms``: the online step per pair (bench model's ``online_seconds_per_pair``, 4 pairs);

in alternating order. Per tree: the medians; per tree after the first: the median and range of
the per-iteration ratios to the baseline (``train_ratio``, ``infer_ratio``), which cancel the
machine's drift. ``NAME=PATH:key=value,key=value`` gives that tree config overrides (e.g. the
baseline's recipe on a newer checkout). The trees share the process and so its C allocator's
setting (``allocator`` in the output, :mod:`dvlo4d.runtime.allocator`): a ratio here is that of
the code alone; what the setting itself saves shows between separate ``dvlo4d bench model``
runs. A baseline checkout beside this one: ``git worktree add ../base <commit>``.
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time
from pathlib import Path
from typing import Any

NAME = "paired"
HELP = "training and online step of several dvlo4d checkouts in one process, alternated: paired ratios (JSON)"
EXAMPLES = (
    "dvlo4d bench paired --config conf/experiment/kitti_paper.yaml --tree base=../base --tree head=. --threads 1",
    "dvlo4d bench paired --config conf/experiment/demo.yaml --batch-size 8 --tree base=../base "
    "--tree head=.:model.pose_solver=procrustes",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="conf/experiment/tiny.yaml", help="experiment YAML, relative to each tree")
    parser.add_argument(
        "--tree",
        action="append",
        required=True,
        metavar="NAME=PATH[:OVERRIDES]",
        help="a checkout's root (repeat; the first is the baseline), with comma-separated key=value overrides",
    )
    parser.add_argument("--batch-size", type=int, default=1, help="clips per training step")
    parser.add_argument("--iters", type=int, default=7, help="alternated iterations (medians over them)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads, 0 = torch's own choice")


def parse_tree(spec: str) -> tuple[str, Path, list[str]]:
    """``NAME=PATH[:k=v,k=v]`` -> (name, resolved path, overrides); a clear error otherwise."""
    name, sep, rest = spec.partition("=")
    if not sep or not name or not rest:
        raise SystemExit(f"--tree {spec!r}: expected NAME=PATH[:key=value,...]")
    path, _, overrides = rest.partition(":")
    root = Path(path).expanduser().resolve()
    if not (root / "dvlo4d" / "__init__.py").is_file():
        raise SystemExit(f"--tree {name}: {root} is not a dvlo4d checkout (no dvlo4d/__init__.py)")
    return name, root, [o for o in overrides.split(",") if o]


def _purge_package() -> None:
    for module in [m for m in sys.modules if m == "dvlo4d" or m.startswith("dvlo4d.")]:
        del sys.modules[module]


def load_tree(root: Path, config: str, overrides: list[str], batch: int) -> dict[str, Any]:
    """The tree's bench-model helpers, its network, optimizer and inputs (its modules stay alive
    through these references after ``sys.modules`` forgets them)."""
    import torch

    saved = {m: mod for m, mod in sys.modules.items() if m == "dvlo4d" or m.startswith("dvlo4d.")}
    _purge_package()
    sys.path.insert(0, str(root))
    try:
        bm = importlib.import_module("dvlo4d.benchmarks.model")
        if not Path(bm.__file__).resolve().is_relative_to(root):
            raise SystemExit(f"{root}: imported dvlo4d from {bm.__file__} instead")
        path = config if Path(config).is_absolute() else str(root / config)
        cfg, net, device = bm._build(path, overrides, False, "cpu")
        H, W, h, w = bm._sizes(cfg)
        cams = cfg.model.num_cameras
        torch.manual_seed(0)
        return {
            "bm": bm,
            "net": net,
            "device": device,
            "train": bm.synthetic_frames(cfg.data.sub_clip_len + 1, batch, H, W, h, w, cameras=cams),
            "online": bm.synthetic_frames(5, 1, H, W, h, w, cameras=cams),
            "opt": torch.optim.Adam(net.parameters(), lr=1e-4),
        }
    finally:
        sys.path.remove(str(root))
        _purge_package()
        sys.modules.update(saved)


def _train_seconds(tree: dict[str, Any], batch: int) -> float:
    tree["net"].train()
    t0 = time.perf_counter()
    tree["bm"].sub_clip_step(tree["net"], tree["opt"], tree["train"], batch, tree["device"])
    return time.perf_counter() - t0


def _online_seconds(tree: dict[str, Any]) -> float:
    tree["net"].eval()
    return tree["bm"].online_seconds_per_pair(tree["net"], tree["online"], tree["device"])


def run(args: argparse.Namespace) -> dict:
    import torch

    from dvlo4d.runtime.allocator import allocator_setting

    if args.threads:
        torch.set_num_threads(args.threads)
    specs = [parse_tree(s) for s in args.tree]
    if len(specs) < 2 or len({n for n, _, _ in specs}) != len(specs):
        raise SystemExit("--tree: at least two, with different names")
    trees = {name: load_tree(root, args.config, ov, args.batch_size) for name, root, ov in specs}
    for tree in trees.values():  # warm-up: allocator pools, Adam state
        _train_seconds(tree, args.batch_size)
        _online_seconds(tree)
    times: dict[str, dict[str, list[float]]] = {n: {"train_ms": [], "infer_ms": []} for n in trees}
    names = list(trees)
    for i in range(args.iters):
        order = names if i % 2 == 0 else names[::-1]
        for n in order:
            times[n]["train_ms"].append(1e3 * _train_seconds(trees[n], args.batch_size))
        for n in order:
            times[n]["infer_ms"].append(1e3 * _online_seconds(trees[n]))
    base = names[0]
    out: dict[str, Any] = {
        "benchmark": NAME,
        "config": args.config,
        "batch": args.batch_size,
        "iters": args.iters,
        "threads": torch.get_num_threads(),
        "allocator": allocator_setting(),
        "baseline": base,
        "trees": {},
    }
    for (name, root, overrides), n in zip(specs, names):
        row: dict[str, Any] = {"path": str(root), "overrides": overrides}
        for key, values in times[n].items():
            row[key] = round(statistics.median(values), 2)
            if n != base:
                ratios = [a / b for a, b in zip(values, times[base][key])]
                stem = key.removesuffix("_ms")
                row[f"{stem}_ratio"] = round(statistics.median(ratios), 3)
                row[f"{stem}_ratio_range"] = [round(min(ratios), 3), round(max(ratios), 3)]
        out["trees"][name] = row
    return out
