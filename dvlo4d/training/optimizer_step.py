"""The parts of one manual optimizer step that are not the loss: the gradient all-reduce only
at the step's last backward, the gradient norm, and the NaN/Inf guard that skips a step.

Training runs under Lightning's manual optimization (Lightning docs, "Manual Optimization"):
:class:`~dvlo4d.training.lit.DVLO4DModule` calls these around its backward passes.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import numpy as np
import torch

log = logging.getLogger(__name__)


def step_seed(seed: int, step: int, rank: int) -> int:
    """A 63-bit seed, a pure function of (seed, step, rank): the model's randomness (dropout,
    random-K grouping) of an optimizer step, the same in a resumed run as in the uninterrupted one."""
    return int(np.random.SeedSequence([seed, step, rank]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def adam(named_parameters: Iterable[tuple[str, torch.nn.Parameter]], optim: Any, lr: float) -> torch.optim.Adam:
    """Adam (Section IV-B) at ``lr``, with SQF's sampling-offset projections at
    ``optim.offset_lr_mult`` x the lr, as Deformable DETR trains them (fundamentalvision/Deformable-DETR,
    main.py ``lr_linear_proj_mult``). Each group keeps its ``initial_lr`` for the step decay."""
    params = list(named_parameters)
    offsets = [p for n, p in params if "sampling_offsets" in n]
    rest = [p for n, p in params if "sampling_offsets" not in n]
    groups = [{"params": rest, "lr": lr, "initial_lr": lr}]
    if offsets:
        slow = lr * optim.offset_lr_mult
        groups.append({"params": offsets, "lr": slow, "initial_lr": slow})
    return torch.optim.Adam(groups, lr=lr, betas=tuple(optim.betas), eps=optim.eps, weight_decay=optim.weight_decay)


def backward_sync(strategy: Any, last: bool) -> AbstractContextManager[Any]:
    """Gradient all-reduce only at the last backward of an optimizer step: the ones before it
    (accumulated micro-batches, ``optim.sub_clips_per_step`` sub-clips) run under DDP's
    ``no_sync`` (Lightning's ``block_backward_sync``) and sum into the local ``.grad``, which the
    last one reduces as a whole: one all-reduce per step instead of one per backward (Lightning
    docs, "Efficient Gradient Accumulation"). A no-op off DDP (``strategy`` None or without it)."""
    block = getattr(strategy, "block_backward_sync", None)
    return nullcontext() if last or block is None else block()


def gradient_norm(parameters: Iterable[torch.nn.Parameter], scaler: Any, device: torch.device) -> torch.Tensor:
    """The L2 norm of all gradients, unscaled by a mixed-precision ``scaler`` (None: none)."""
    grads = [p.grad.detach().norm() for p in parameters if p.grad is not None]
    norm = torch.stack(grads).norm() if grads else torch.zeros((), device=device)
    return norm / scaler.get_scale() if scaler is not None else norm


class NonfiniteGuard:
    """NaN/Inf guard: a skipped step (weights untouched) is counted, and after ``limit`` such
    steps (``trainer.max_nonfinite_steps``; 0: no limit) training stops with an error."""

    def __init__(self, limit: int, count: int = 0) -> None:
        self.limit = int(limit)
        self.count = int(count)

    def skip(self, what: str, keys: list[str]) -> None:
        """Count a step skipped for a non-finite ``what`` (loss, gradient) of the clips ``keys``."""
        self.count += 1
        log.warning("non-finite %s in a sub-clip of clips %s: step skipped (%d so far)", what, keys, self.count)
        if self.limit and self.count >= self.limit:
            raise FloatingPointError(
                f"{self.count} non-finite training steps (limit trainer.max_nonfinite_steps={self.limit}); "
                f"last clips {keys}"
            )
