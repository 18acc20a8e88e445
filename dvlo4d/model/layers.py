"""Small building blocks shared by the network's modules: the MLP builder and masked reductions.

Every reduction over a neighbour set or a memory bank is masked: empty pixels, empty windows
and empty banks must never leak into a max, a softmax or an attention (as in EfficientLO-Net, IRMVLab/EfficientLO-Net),
and an all-invalid set gives zeros, never NaN.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import torch
import torch.utils.checkpoint
from torch import nn


class ChannelLastBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the leading positions of a channel-last tensor (..., C).

    With ``valid`` (a bool mask of the leading shape, e.g. (B, N, K) neighbour slots) the batch
    statistics are taken over the valid positions only: an empty neighbour slot carries whatever
    its index happened to gather, and must not shift the mean and variance that every valid slot
    is normalised with (EfficientLO-Net normalises its padded slots too; ours do not). With
    ``sync`` (``trainer.sync_batchnorm`` under DDP) the sums are all-reduced over the ranks, so
    the statistics are those of the global batch. Statistics are computed in float32 (float64 input: float64).
    """

    sync: bool = False

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        flat = x.reshape(-1, x.shape[-1])  # (P, C)
        if not self.training or (valid is None and not self.sync):
            return super().forward(flat).view(x.shape)
        keep = (
            torch.ones(flat.shape[0], 1, dtype=torch.bool, device=x.device) if valid is None else valid.reshape(-1, 1)
        )
        dtype = torch.promote_types(x.dtype, torch.float32)  # half types in float32, float64 kept
        xf = torch.where(
            keep, flat.to(dtype), torch.zeros((), device=x.device, dtype=dtype)
        )  # invalid slots: 0, NaN-safe
        w = keep.to(dtype)
        count, total = self._reduce(w.sum(), xf.sum(0))
        mean = total / count.clamp_min(1.0)  # (C,)
        (sq,) = self._reduce(((xf - mean) * w).pow(2).sum(0))
        var = sq / count.clamp_min(1.0)  # biased, as BatchNorm normalises with
        self._track(mean, var, count)
        out = (flat.to(dtype) - mean) * torch.rsqrt(var + self.eps)
        if self.affine:
            out = out * self.weight + self.bias
        return out.to(x.dtype).view(x.shape)

    def _reduce(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Sums over the ranks when ``sync`` (differentiable all-reduce), else as they are."""
        if not (self.sync and torch.distributed.is_available() and torch.distributed.is_initialized()):
            return tensors
        from torch.distributed.nn.functional import all_reduce

        return tuple(all_reduce(t) for t in tensors)

    @torch.no_grad()
    def _track(self, mean: torch.Tensor, var: torch.Tensor, count: torch.Tensor) -> None:
        """Running statistics as ``nn.BatchNorm1d`` keeps them (unbiased variance, momentum)."""
        if not self.track_running_stats:
            return
        self.num_batches_tracked += 1
        momentum = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
        unbiased = var * (count / (count - 1).clamp_min(1.0))
        self.running_mean.lerp_(mean.to(self.running_mean.dtype), momentum)
        self.running_var.lerp_(unbiased.to(self.running_var.dtype), momentum)


class ChannelFirstBatchNorm(ChannelLastBatchNorm):
    """:class:`ChannelLastBatchNorm` for channel-first maps (B, C, H, W): what a ``BatchNorm2d``
    becomes under ``trainer.sync_batchnorm`` (``torch.nn.SyncBatchNorm`` runs on GPUs only)."""

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        return super().forward(x.movedim(1, -1), valid).movedim(-1, 1)


def synchronise_batchnorm(module: nn.Module) -> nn.Module:
    """``module`` with every BatchNorm all-reducing its statistics over the DDP ranks (in place):
    channel-last ones get ``sync``, ``BatchNorm2d`` layers become :class:`ChannelFirstBatchNorm`
    with the same parameters and running statistics (state-dict keys unchanged)."""
    for name, child in module.named_children():
        if isinstance(child, ChannelLastBatchNorm):
            child.sync = True
        elif isinstance(child, nn.BatchNorm2d):
            synced = ChannelFirstBatchNorm(
                child.num_features, child.eps, child.momentum, child.affine, child.track_running_stats
            )
            synced.load_state_dict(child.state_dict())
            synced.sync = True
            setattr(module, name, synced.to(next(child.buffers(), torch.zeros(())).device))
        else:
            synchronise_batchnorm(child)
    return module


class MaskedSequential(nn.Sequential):
    """``nn.Sequential`` of position-wise layers whose BatchNorm statistics skip invalid positions.

    Called with ``valid`` (a bool mask of the leading shape of x (..., C)), the layers run on the
    valid rows only and the invalid rows of the output are zeros: every layer is position-wise
    and every BatchNorm takes its statistics over the valid rows, so the valid rows are those
    of the whole tensor with masked statistics, without the work on empty neighbour slots
    (~20 % of them) and with PyTorch's own BatchNorm kernel. Every reader of such an output
    masks the invalid slots (masked max, masked softmax). Under ``trainer.sync_batchnorm``, or
    with fewer than two valid rows in training (no batch statistics), the whole tensor runs
    with the mask handed to each BatchNorm; the invalid rows of the output are zeros either way.
    Outside training every BatchNorm is folded into the Linear before it (:meth:`folded`).
    """

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        if valid is None:
            return self._layers(x)
        flat = x.reshape(-1, x.shape[-1])  # (P, C)
        rows = valid.reshape(-1).nonzero().squeeze(1)  # (P_valid,)
        if (self.training and rows.numel() < 2) or any(getattr(m, "sync", False) for m in self):
            for layer in self:
                x = layer(x, valid) if isinstance(layer, ChannelLastBatchNorm) else layer(x)
            return torch.where(valid.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))
        y = self._layers(flat.index_select(0, rows))  # (P_valid, C_out)
        out = y.new_zeros(flat.shape[0], y.shape[-1]).index_copy(0, rows, y)
        return out.view(*x.shape[:-1], y.shape[-1])

    def folded(self) -> list[tuple[torch.Tensor, torch.Tensor | None, nn.Module | None]] | None:
        """Outside training: the layers as ``(weight, bias, activation)`` steps, each BatchNorm
        (running statistics: a per-channel affine map) folded into the Linear before it,
        ``gamma (W x + b - mu) / sqrt(var + eps) + beta = (s W) x + s (b - mu) + beta`` with
        ``s = gamma / sqrt(var + eps)``; one matmul and one in-place activation per layer instead
        of a matmul, a BatchNorm pass and a new activation tensor. None in training, for a
        BatchNorm without running statistics, or for a layer it does not know."""
        if self.training:
            return None
        steps: list[tuple[torch.Tensor, torch.Tensor | None, nn.Module | None]] = []
        layers = list(self)
        i = 0
        while i < len(layers):
            linear = layers[i]
            if not isinstance(linear, nn.Linear):
                return None
            weight, bias = linear.weight, linear.bias
            i += 1
            if i < len(layers) and isinstance(layers[i], nn.BatchNorm1d):
                norm = layers[i]
                if norm.running_mean is None or norm.running_var is None:
                    return None
                scale = torch.rsqrt(norm.running_var + norm.eps)  # (C,)
                shift = -norm.running_mean if bias is None else bias - norm.running_mean
                if norm.affine:
                    scale = scale * norm.weight
                weight, bias = weight * scale.unsqueeze(1), shift * scale
                if norm.affine:
                    bias = bias + norm.bias
                i += 1
            activation = None
            if i < len(layers) and isinstance(layers[i], (nn.ReLU, nn.LeakyReLU)):
                activation = layers[i]
                i += 1
            steps.append((weight, bias, activation))
        return steps

    def _layers(self, x: torch.Tensor) -> torch.Tensor:
        """The layers on position-wise rows x (..., C): the folded steps outside training."""
        steps = self.folded()
        return super().forward(x) if steps is None else _run_folded(steps, x)

    def grouped(
        self,
        slots: torch.Tensor | list[torch.Tensor],
        tables: list[tuple[torch.Tensor, torch.Tensor | None]],
        valid: torch.Tensor,
        *,
        through: nn.Linear | None = None,
    ) -> torch.Tensor:
        """``self(cat([through(s_1), s_2, ..., t_1[i_1], t_2[i_2], ...], -1), valid)`` without building
        the concatenation.

        A neighbour MLP's input is per-slot values (relative positions, an encoding of them)
        beside features gathered from a table (the neighbour's, or the query's own, the same for
        its K slots). The first Linear is linear in each part, so each table goes through its
        columns of the weight once per table row (M rows, instead of once per slot: B N K) and the
        products are gathered, ``W [s; t[i]] = W_s s + (W_t t)[i]`` (a table at least half as wide as
        the first layer; a narrower one is gathered into the per-slot input, which costs fewer
        memory passes than the products' gather and sum); a Linear ``through`` that the
        first slot part passes first is folded into those columns, ``W_s (A s + b) = (W_s A) s +
        W_s b``. Only the valid slots are computed. Equal to the concatenated call within float
        rounding, gradients included (``tests/model/test_fast_paths.py``).

        Args:
            slots: (B, N, K, C_s) per-slot inputs, or a list of them (concatenated in order).
            tables: (table (B, M, C_t), index (B, N, K) into its M rows, or None for the
                query's own row: table (B, N, C_t)).
            valid: (B, N, K) bool.
            through: a Linear applied to the first slot part before this MLP.
        Returns:
            (B, N, K, C_out), zeros at invalid slots.
        """
        slots = [slots] if isinstance(slots, torch.Tensor) else list(slots)
        B, N, K = valid.shape
        first = self[0]
        if not isinstance(first, nn.Linear):
            raise TypeError("grouped() needs an MLP that starts with a Linear layer")
        flat = valid.reshape(-1)
        rows = flat.nonzero().squeeze(1)  # (P_valid,) slot ids in B * N * K
        if (self.training and rows.numel() < 2) or any(getattr(m, "sync", False) for m in self):
            parts = [through(slots[0]) if through is not None else slots[0], *slots[1:]]
            for table, index in tables:
                if index is None:
                    parts.append(table.unsqueeze(2).expand(B, N, K, table.shape[-1]))
                else:
                    picked = table.gather(1, index.reshape(B, N * K, 1).expand(B, N * K, table.shape[-1]))
                    parts.append(picked.reshape(B, N, K, -1))
            return self(torch.cat(parts, -1), valid)
        widths = [through.out_features if through is not None else slots[0].shape[-1]]
        widths += [s.shape[-1] for s in slots[1:]] + [t.shape[-1] for t, _ in tables]
        steps = self.folded()  # outside training: the first BatchNorm folded into the first Linear
        weight, bias = (first.weight, first.bias) if steps is None else steps[0][:2]
        weights = list(weight.split(widths, dim=1))
        if through is not None:  # W_s (A s + b) = (W_s A) s + W_s b
            folded = weights[0] @ through.weight  # (C_1, C_s)
            shift = weights[0] @ through.bias if through.bias is not None else None
            bias = shift if bias is None else (bias if shift is None else bias + shift)
            weights[0] = folded
        # a narrow table is gathered into the per-slot input (one matmul with the slots); a wide
        # one is projected per table row and the products gathered (fewer FLOPs than passes saved)
        inputs = [part.reshape(-1, part.shape[-1]).index_select(0, rows) for part in slots]  # (P_valid, C)
        columns, projected = list(weights[: len(slots)]), []
        for (table, index), w in zip(tables, weights[len(slots) :]):
            if index is None:
                at = rows // K  # the query's row b * N + n
            else:
                at = rows // (N * K) * table.shape[1] + index.reshape(-1).index_select(0, rows)
            flat_table = table.reshape(-1, table.shape[-1])  # (B * M, C_t)
            if 2 * table.shape[-1] < w.shape[0]:
                inputs.append(flat_table.index_select(0, at))
                columns.append(w)
            else:
                projected.append((nn.functional.linear(flat_table, w), at))  # (B * M, C_1)
        h = nn.functional.linear(torch.cat(inputs, -1) if len(inputs) > 1 else inputs[0], torch.cat(columns, 1), bias)
        for table_out, at in projected:
            h = h.add_(table_out.index_select(0, at))  # h: this call's own matmul output
        if steps is None:
            for layer in list(self)[1:]:
                h = layer(h)  # (P_valid, C_out)
        else:
            h = _run_folded(steps[1:], _activate_(h, steps[0][2]))
        out = h.new_zeros(flat.shape[0], h.shape[-1]).index_copy(0, rows, h)
        return out.view(B, N, K, h.shape[-1])


def _run_folded(
    steps: list[tuple[torch.Tensor, torch.Tensor | None, nn.Module | None]], x: torch.Tensor
) -> torch.Tensor:
    """x (..., C) through :meth:`MaskedSequential.folded` steps: a Linear and an in-place activation each."""
    for weight, bias, activation in steps:
        x = _activate_(nn.functional.linear(x, weight, bias), activation)
    return x


def _activate_(x: torch.Tensor, activation: nn.Module | None) -> torch.Tensor:
    """``activation(x)`` in place on a Linear's fresh output x (ReLU or LeakyReLU; None: x)."""
    if activation is None:
        return x
    if isinstance(activation, nn.LeakyReLU):
        return nn.functional.leaky_relu_(x, activation.negative_slope)
    return x.relu_()


def make_mlp(
    in_dim: int, widths: list[int], *, activation: str = "relu", batch_norm: bool = False, activate_last: bool = False
) -> MaskedSequential:
    """The one MLP builder of the network: ``Linear -> [BatchNorm] -> activation`` per width on
    channel-last tensors (..., C).

    ``activation``: ``"relu"`` or ``"leaky_relu"`` (slope 0.1, DVLO's fusion MLPs,
    IRMVLab/DVLO). ``batch_norm=True, activate_last=True`` is EfficientLO-Net's shared
    MLP (1x1 conv, no bias, + BN + ReLU after every layer, the last included;
    IRMVLab/EfficientLO-Net); the defaults give the two-layer ``Linear -> act -> Linear`` heads of the fusion and
    the TIU. Layer indices are those of ``nn.Sequential`` (``0`` = first Linear). Called as
    ``mlp(x, valid)``, its BatchNorm statistics skip the positions where ``valid`` is False.
    """
    if activation not in ("relu", "leaky_relu"):
        raise ValueError(f"activation: 'relu' or 'leaky_relu', got {activation!r}")
    layers: list[nn.Module] = []
    for i, width in enumerate(widths):
        layers.append(nn.Linear(in_dim, width, bias=not batch_norm))
        if batch_norm:
            layers.append(ChannelLastBatchNorm(width))
        if activate_last or i < len(widths) - 1:
            layers.append(nn.LeakyReLU(0.1) if activation == "leaky_relu" else nn.ReLU())
        in_dim = width
    return MaskedSequential(*layers)


def shared_mlp(in_dim: int, widths: list[int]) -> MaskedSequential:
    """EfficientLO-Net's shared MLP: :func:`make_mlp` with BN and ReLU after every layer."""
    return make_mlp(in_dim, widths, batch_norm=True, activate_last=True)


def rename_legacy_keys(state_dict: dict, prefix: str) -> None:
    """Checkpoint compatibility (in place): keys of the network before the one MLP builder and the
    Table VII fusion options. ``SharedMLP`` held ``linears.i`` / ``norms.i`` (now Sequential
    indices ``3i`` / ``3i + 1``), the level fusion held its SQF as ``sqf`` (now ``local``)."""
    pattern = re.compile(r"(^|\.)(linears|norms)\.(\d+)\.")
    for key in [k for k in state_dict if k.startswith(prefix)]:
        new = pattern.sub(lambda m: f"{m.group(1)}{3 * int(m.group(3)) + (m.group(2) == 'norms')}.", key)
        new = new.replace(".sqf.", ".local.")
        if new != key:
            state_dict[new] = state_dict.pop(key)


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over ``dim`` restricted to ``mask`` (broadcastable bool); all-masked -> zeros.

    Masked logits become the dtype's lowest value, whose exponential next to any valid logit is
    0; a set with no valid entry gets a uniform softmax, which the final ``* mask`` zeroes (three
    passes, PyTorch's softmax kernel forward and backward)."""
    neg = torch.finfo(logits.dtype).min
    return torch.softmax(logits.masked_fill(~mask, neg), dim=dim) * mask


def masked_max(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Max over ``dim`` of entries where ``mask`` (x: (..., K, C), mask (..., K) for dim=-2);
    positions with no valid entry give zeros."""
    m = mask.unsqueeze(-1) if mask.dim() < x.dim() else mask
    neg = torch.finfo(x.dtype).min
    out = torch.where(m, x, torch.full_like(x, neg)).amax(dim=dim)
    any_valid = m.any(dim=dim)
    return torch.where(any_valid, out, torch.zeros_like(out))


def masked_softmax_pool(embedding: torch.Tensor, logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``sum_i softmax_i(M_i) * E_i`` per channel over the valid points only
    (EfficientLO-Net ``softmax_valid``, IRMVLab/EfficientLO-Net; the paper's ``E (.) M``).

    Args:
        embedding: (B, N, D) E; logits: (B, N, D) learnable mask M; valid: (B, N) bool.
    Returns:
        (B, D) pooled embedding (zeros for a scan without valid points).
    """
    weights = masked_softmax(logits, valid.unsqueeze(-1), dim=1)  # (B, N, D)
    return (weights * embedding).sum(dim=1)


class MaskedMultiheadAttention(nn.Module):
    """Multi-head scaled dot-product attention with a key mask that tolerates empty key sets.

    ``torch.nn.MultiheadAttention`` returns NaN when every key of a query is masked (an empty
    memory bank at the first frame); this one returns zeros there.
    """

    def __init__(self, *, query_dim: int, key_dim: int, embed_dim: int, heads: int) -> None:
        super().__init__()
        if embed_dim % heads:
            raise ValueError(f"{heads} heads do not divide {embed_dim} channels")
        self.heads = heads
        self.q = nn.Linear(query_dim, embed_dim)
        self.k = nn.Linear(key_dim, embed_dim)
        self.v = nn.Linear(key_dim, embed_dim)
        self.out = nn.Linear(embed_dim, query_dim)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        """query (B, Nq, Cq), keys (B, Nk, Ck), key_valid (B, Nk) bool -> (B, Nq, Cq)."""
        B, Nq, _ = query.shape
        Nk = keys.shape[1]
        h = self.heads
        q = self.q(query).reshape(B, Nq, h, -1).transpose(1, 2)  # (B, h, Nq, d)
        k = self.k(keys).reshape(B, Nk, h, -1).transpose(1, 2)  # (B, h, Nk, d)
        v = self.v(keys).reshape(B, Nk, h, -1).transpose(1, 2)  # (B, h, Nk, d)
        logits = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5  # (B, h, Nq, Nk)
        attn = masked_softmax(logits, key_valid[:, None, None, :], dim=-1)
        out = (attn @ v).transpose(1, 2).reshape(B, Nq, -1)  # (B, Nq, h*d)
        return self.out(out)


def init_pose_output(q_layer: nn.Linear, t_layer: nn.Linear) -> None:
    """Start a pose output at the identity: zero weights, quaternion bias (1, 0, 0, 0), zero
    translation bias. Gradients still reach the weights from the first step (``dL/dW = x``); only
    the layers below wait one step. Without it a freshly built head emits rotations of 70-170
    deg, so every refinement level warps its points by a random rotation before its cost volume
    (the references leave the initialisation to PyTorch's default; ``model.pose_init``)."""
    with torch.no_grad():
        for layer in (q_layer, t_layer):
            layer.weight.zero_()
            layer.bias.zero_()
        q_layer.bias[0] = 1.0


def maybe_checkpoint(fn: Callable[..., Any], *args: Any, enabled: bool) -> Any:
    """``fn(*args)``, recomputed in the backward pass (``torch.utils.checkpoint``) when
    ``enabled`` and gradients are on. The RNG state is restored for the recomputation, so
    random-K grouping picks the same neighbours both times."""
    if enabled and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(fn, *args, use_reentrant=False, preserve_rng_state=True)
    return fn(*args)
