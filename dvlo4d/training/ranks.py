"""The two collectives the LightningModule needs besides DDP's gradient all-reduce (no-ops on
one process): rank 0's buffers to every rank, and a count summed over the ranks."""

from __future__ import annotations

from collections.abc import Iterable

import torch


def distributed() -> bool:
    """True inside an initialised torch.distributed process group."""
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def broadcast_from_rank0(tensors: Iterable[torch.Tensor]) -> None:
    """Every rank's ``tensors`` replaced, in place, by rank 0's."""
    if distributed() and torch.distributed.get_world_size() > 1:
        for t in tensors:
            torch.distributed.broadcast(t.data, src=0)


def sum_over_ranks(value: float, device: torch.device) -> float:
    """``value`` summed over the ranks (itself on one process)."""
    total = torch.tensor(float(value), device=device)
    if distributed() and torch.distributed.get_world_size() > 1:
        torch.distributed.all_reduce(total)
    return float(total.item())
