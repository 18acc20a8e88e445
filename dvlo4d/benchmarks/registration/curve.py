"""One registration curve: a fresh network trained on pairs of one kind, scored at fixed steps,
and the state that lets a long curve go on in a later session (``--checkpoint-every``,
``--resume``).

The state (``<out>/state_<kind>.pt``) holds the network, the Adam state, both random generators,
the curve so far and the run's ``meta`` (config, overrides, seed, world); a resumed curve must
have the same ``meta``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from dvlo4d.benchmarks.registration.frames import Sequence
from dvlo4d.benchmarks.registration.pairs import batch_of, sample_pair
from dvlo4d.benchmarks.registration.scores import estimate_pairs, score
from dvlo4d.runtime.files import atomic_write


def save_state(
    path: Path,
    module: Any,
    opt: Any,
    rng: np.random.Generator,
    step: int,
    train_s: float,
    wall_s: float,
    points: list[dict],
    meta: dict,
) -> None:
    """Everything a curve needs to go on, written whole (:func:`dvlo4d.runtime.files.atomic_write`)."""
    import torch

    with atomic_write(path, "wb") as f:
        torch.save(
            {
                "step": step,
                "train_s": train_s,
                "wall_s": wall_s,
                "points": json.dumps(points),
                "meta": json.dumps(meta, sort_keys=True),
                "rng": json.dumps(rng.bit_generator.state),
                "torch_rng": torch.get_rng_state(),
                "net": module.state_dict(),
                "opt": opt.state_dict(),
            },
            f,
        )


def load_state(path: Path, meta: dict) -> dict:
    """The state saved at ``path``; refused (``SystemExit``) when its ``meta`` is not ``meta``."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)
    saved = json.loads(state["meta"])
    if saved != json.loads(json.dumps(meta, sort_keys=True)):
        diff = sorted(k for k in set(saved) | set(meta) if saved.get(k) != meta.get(k))
        raise SystemExit(
            f"bench registration --resume: {path} was saved by another run (differs in {', '.join(diff)}); "
            "use another --out or drop --resume"
        )
    return state


def registration_curve(
    cfg: Any,
    kind: str,
    train: list[Sequence],
    validation: dict[str, list],
    steps: int,
    every: int,
    seed: int,
    state_path: Path | None = None,
    checkpoint_every: int = 0,
    resume: bool = False,
    meta: dict | None = None,
    on_save: Any = None,
) -> list[dict]:
    """Train a fresh module on ``kind`` pairs for ``steps`` optimizer steps; score the
    ``validation`` batches (name -> batches) at step 0 and every ``every`` steps.

    With ``state_path`` and ``checkpoint_every`` > 0 the state is saved every ``checkpoint_every``
    steps and at the last one, then ``on_save(points)`` is called; ``resume`` continues from a
    saved state (``meta`` must match the saved one)."""
    import torch

    from dvlo4d.training.lit import DVLO4DModule

    meta = {"kind": kind, "seed": seed, **(meta or {})}
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    module = DVLO4DModule(cfg)
    module.train()
    opt = module.configure_optimizers()
    B, reverse = int(cfg.data.batch_size), float(cfg.data.reverse_prob)
    points, train_s, wall_s, start = [], 0.0, 0.0, 1
    saving = state_path is not None and checkpoint_every > 0
    if resume and state_path is not None and state_path.is_file():
        state = load_state(state_path, meta)
        module.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = json.loads(state["rng"])
        torch.set_rng_state(state["torch_rng"])
        points, train_s, wall_s = json.loads(state["points"]), float(state["train_s"]), float(state["wall_s"])
        start = int(state["step"]) + 1
        print(
            f"[bench registration] {kind}: resumed at step {start - 1} from {state_path}", file=sys.stderr, flush=True
        )
    wall0 = time.perf_counter() - wall_s

    def record(step: int, loss: float) -> None:
        scores = {name: score(module, batches) for name, batches in validation.items()}
        points.append(
            {
                "step": step,
                "pairs_seen": step * B,
                "train_s": round(train_s, 2),
                "pairs_per_s": round(step * B / train_s, 4) if train_s > 0 else None,
                "loss": loss,
                **scores,
                "wall_s": round(time.perf_counter() - wall0, 1),
            }
        )
        shown = " ".join(
            f"{n} fwd {v['forward_corr'] if v['forward_corr'] is None else round(v['forward_corr'], 3)}"
            f" yaw {v['yaw_corr'] if v['yaw_corr'] is None else round(v['yaw_corr'], 3)}"
            for n, v in scores.items()
        )
        print(f"[bench registration] {kind} step {step}: loss {loss:.4g} {shown}", file=sys.stderr, flush=True)

    def save(step: int) -> None:
        save_state(state_path, module, opt, rng, step, train_s, time.perf_counter() - wall0, points, meta)
        if on_save is not None:
            on_save(points)

    if start == 1:
        record(0, float("nan"))
    for step in range(start, steps + 1):
        t0 = time.perf_counter()
        prev, cur, T = batch_of([sample_pair(kind, train, rng, reverse) for _ in range(B)], cfg)
        loss = module.pair_losses(estimate_pairs(module, prev, cur), T).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        train_s += time.perf_counter() - t0
        if step % every == 0 or step == steps:
            record(step, loss.item())
        if saving and (step % checkpoint_every == 0 or step == steps):
            save(step)
    return points
