"""``--probe``: no training; the saved states of ``--out`` put through the pair probes of
:mod:`dvlo4d.evaluation.probe` (identical, normal and reversed validation pairs, per level) into
``<out>/probe.json``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from dvlo4d.benchmarks.registration.curve_data import load_world, parse_validation
from dvlo4d.benchmarks.registration.frames import Frame, Sequence
from dvlo4d.benchmarks.registration.pairs import batch_of
from dvlo4d.benchmarks.registration.results import NAME, write_result
from dvlo4d.benchmarks.registration.scores import estimate_pairs

PROBE_PAIRS = 8


def probe_module(module: Any, seq: Sequence, cfg: Any, pairs: int = PROBE_PAIRS) -> dict:
    """The pair probes of :mod:`dvlo4d.evaluation.probe` on ``pairs`` evenly spaced pairs of
    ``seq`` (empty banks, eval mode), for the refined pose and every level: mean forward motion
    [m] of normal and reversed pairs (a network that registers flips its sign), mean |t| [m] and
    |yaw| [deg] of a frame paired with itself (truth 0), and the truth of the normal pairs."""
    import torch

    from dvlo4d.evaluation.probe import yaw_deg
    from dvlo4d.geometry import quat_to_matrix

    idx = np.linspace(0, len(seq.rel) - 1, pairs).astype(int)
    was_training = module.training
    module.eval()

    def poses(prev: list[Frame], cur: list[Frame]) -> dict:
        a, b, _ = batch_of([(p, c, np.eye(4)) for p, c in zip(prev, cur)], cfg)
        with torch.no_grad():
            out = estimate_pairs(module, a, b)
        qs, ts = [*out.q, out.q_re], [*out.t, out.t_re]
        names = [f"l{len(out.q) - 1 - l}" for l in range(len(out.q))] + ["refined"]
        return {n: (t.numpy(), yaw_deg(quat_to_matrix(q).numpy())) for n, q, t in zip(names, qs, ts)}

    try:
        frames = [(seq.frames[i], seq.frames[i + 1]) for i in idx]
        normal = poses([f for f, _ in frames], [g for _, g in frames])
        reverse = poses([g for _, g in frames], [f for f, _ in frames])
        same = poses([f for f, _ in frames], [f for f, _ in frames])
    finally:
        module.train(was_training)
    truth = seq.rel[idx]
    result = {
        "pairs": int(pairs),
        "true_forward": float(truth[:, 0, 3].mean()),
        "true_abs_yaw": float(np.abs(np.degrees(np.arctan2(truth[:, 1, 0], truth[:, 0, 0]))).mean()),
    }
    for name in normal:
        result[name] = {
            "forward": float(normal[name][0][:, 0].mean()),
            "reversed_forward": float(reverse[name][0][:, 0].mean()),
            "identical_translation": float(np.linalg.norm(same[name][0], axis=1).mean()),
            "identical_abs_yaw": float(np.abs(same[name][1]).mean()),
            "abs_yaw": float(np.abs(normal[name][1]).mean()),
        }
    return result


def probe_states(args: argparse.Namespace) -> dict:
    """``--probe``: every ``<out>/state_*.pt`` probed on the validation sequence of its world."""
    import torch

    from dvlo4d.training.lit import DVLO4DModule

    out = Path(args.out)
    states = sorted(out.glob("state_*.pt"))
    if not states:
        raise SystemExit(f"bench registration --probe: no state_*.pt in {out}")
    cfg, _, val, _ = load_world(args)
    names = list(parse_validation(args.validation_sequences)) if args.preset == "kitti" else ["32"]
    result = {"benchmark": NAME, "probe": True, "validation_sequences": names, "states": {}}
    for path in states:
        state = torch.load(path, map_location="cpu", weights_only=True)
        saved = json.loads(state["meta"])
        if saved.get("overrides") != list(args.overrides):
            raise SystemExit(
                f"bench registration --probe: {path} was trained with overrides {saved.get('overrides')}, "
                f"not {list(args.overrides)}: give the same ones"
            )
        torch.manual_seed(0)
        module = DVLO4DModule(cfg)
        module.load_state_dict(state["net"])
        result["states"][path.stem.removeprefix("state_")] = {
            "step": int(state["step"]),
            "meta": saved,
            **{name: probe_module(module, seq, cfg, args.probe_pairs) for name, seq in zip(names, val)},
        }
    write_result(out / "probe.json", result)
    return result
