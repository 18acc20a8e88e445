"""Temporal Interaction and Update (Section III-D); the memory it reads (MFB, MPB) is
:mod:`dvlo4d.model.memory`.

Temporal Interaction: the pose history is encoded by a temporal encoder, an MHSA followed by an
LSTM, separately for quaternions (``Q_enc``) and translations (``T_enc``); ``E_ego`` of the
current frame attends to the MFB (Eq. 3, MHCA); MLPs on ``[E_ego, Q_enc]`` and
``[E_ego, T_enc]`` give the coarsest-level pose (Eq. 4-5). Temporal Update: MLPs re-encode the
finest pose ``(q^0, t^0)`` into ``F_q0``, ``F_t0``; MLPs on ``[F_q0, Q_enc]`` and
``[F_t0, T_enc]`` give ``(q^re, t^re)`` (Eq. 6-7).

Two readings of Eq. 6-7 (``model.tiu_update``): ``"direct"`` regresses ``(q^re, t^re)`` as the
equations are written; ``"residual"`` lets the same MLPs regress a correction ``(dq, dt)``
composed onto ``(q^0, t^0)`` like a refinement level (``q^re = dq q^0``,
``t^re = dq t^0 dq^-1 + dt``), so an untrained update passes the finest pose through instead of
having to learn the identity map to 0.01-radian precision first.

``"anchored"`` is ``"residual"`` with the correction measured against the same MLPs' output for
zero motion and the same history, ``dq = MLP(F_q0, Q_enc) MLP(F_id, Q_enc)^-1``, ``dt =
MLP(F_t0, T_enc) - MLP(F_0, T_enc)`` [ours]: what the MLPs would add to any pose alike (a bias) cancels,
so a frame paired with itself stays put. Trained demo checkpoints of ``"residual"`` added a
near-constant turn (-0.014 and +0.061 deg per pair, std 0.0003-0.0035 deg over a held-out
sequence), learned while the levels still under-measured turns, which became a drift of 2-8
deg/100 m at test.

With an empty MPB (the first pair of a sequence, the first pair of every training clip) there is
no history to update with, and the Temporal Update passes ``(q^0, t^0)`` through [ours; the paper
leaves this case open]: a trained update otherwise adds what it learned to add on average, e.g.
a turn to a frame paired with itself.
"""

from __future__ import annotations

import torch
from torch import nn

from dvlo4d.geometry import qt_compose, quat_conjugate, quat_multiply, quat_normalize
from dvlo4d.model.layers import MaskedMultiheadAttention, init_pose_output, make_mlp
from dvlo4d.model.memory import MemoryState
from dvlo4d.model.precision import float32_region


class TemporalEncoder(nn.Module):
    """MHSA then LSTM over a pose history (B, T_h, C) -> (B, dim) (Section III-D).

    The history is embedded (plus a learnable embedding of the slot), self-attends over its
    valid frames (residual + LayerNorm), and the LSTM runs oldest to newest; empty slots enter
    the LSTM as zeros with a validity flag. Its last hidden state is ``Q_enc`` / ``T_enc``.
    """

    def __init__(self, *, in_dim: int, dim: int, heads: int, history_len: int) -> None:
        super().__init__()
        self.embed = nn.Linear(in_dim, dim)
        self.slot = nn.Parameter(torch.zeros(history_len, dim))
        nn.init.normal_(self.slot, std=0.02)
        self.attention = MaskedMultiheadAttention(query_dim=dim, key_dim=dim, embed_dim=dim, heads=heads)
        self.norm = nn.LayerNorm(dim)
        self.lstm = nn.LSTM(dim + 1, dim, batch_first=True)

    @float32_region
    def forward(self, history: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """history (B, T_h, C), valid (B, T_h) bool -> (B, dim); float32 under autocast: the pose
        history is geometry, and oneDNN's CPU LSTM has no bfloat16 kernel (model/precision.py)."""
        keep = valid.unsqueeze(-1).to(history.dtype)  # (B, T_h, 1)
        x = self.embed(history) + self.slot  # (B, T_h, dim)
        x = self.norm(x + self.attention(x, x, valid)) * keep
        _, (h, _) = self.lstm(torch.cat([x, keep], -1))
        return h[-1]  # (B, dim)


class TemporalInteraction(nn.Module):
    """Eq. 3-5: coarsest-level ``(q^{L-1}, t^{L-1})`` from ``E_ego`` and the memory.

    The MHCA of ``E_ego`` over the MFB is added to ``E_ego`` (a residual, so that with an empty
    bank the current feature passes unchanged; the paper's Eq. 3 writes the attention alone).
    """

    def __init__(
        self,
        *,
        feature_dim: int,
        dim: int,
        heads: int,
        hidden: int,
        history_len: int,
        identity_init: bool = False,
        activation: str = "leaky_relu",
    ) -> None:
        super().__init__()
        self.quat_encoder = TemporalEncoder(in_dim=4, dim=dim, heads=heads, history_len=history_len)
        self.trans_encoder = TemporalEncoder(in_dim=3, dim=dim, heads=heads, history_len=history_len)
        self.cross_attention = MaskedMultiheadAttention(
            query_dim=feature_dim, key_dim=feature_dim, embed_dim=feature_dim, heads=heads
        )
        self.head_q = make_mlp(feature_dim + dim, [hidden, 4], activation=activation)
        self.head_t = make_mlp(feature_dim + dim, [hidden, 3], activation=activation)
        if identity_init:
            init_pose_output(self.head_q[-1], self.head_t[-1])

    def encode_history(self, memory: MemoryState) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Q_enc, T_enc)`` (B, dim) each, from the MPB."""
        valid = memory.poses.valid
        return self.quat_encoder(memory.poses.q, valid), self.trans_encoder(memory.poses.t, valid)

    @float32_region
    def forward(
        self, e_ego: torch.Tensor, memory: MemoryState, q_enc: torch.Tensor, t_enc: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """e_ego (B, D) -> q (B, 4) unit, t (B, 3); float32 under autocast (model/precision.py)."""
        bank = memory.features
        attended = self.cross_attention(e_ego.unsqueeze(1), bank.values, bank.valid).squeeze(1)
        e = e_ego + attended  # Eq. 3
        q = quat_normalize(self.head_q(torch.cat([e, q_enc], -1)))  # Eq. 4
        t = self.head_t(torch.cat([e, t_enc], -1))  # Eq. 5
        return q, t


class TemporalUpdate(nn.Module):
    """Eq. 6-7: ``(q^re, t^re)`` from the finest-level ``(q^0, t^0)`` and the pose history,
    ``mode`` "direct" or "residual" (module docstring)."""

    def __init__(
        self,
        *,
        dim: int,
        hidden: int,
        mode: str = "direct",
        identity_init: bool = False,
        activation: str = "leaky_relu",
    ) -> None:
        super().__init__()
        if mode not in ("direct", "residual", "anchored"):
            raise ValueError(f"TemporalUpdate mode must be 'direct', 'residual' or 'anchored', got {mode!r}")
        self.mode = mode
        self.encode_q = make_mlp(4, [hidden, dim], activation=activation)  # F_q0
        self.encode_t = make_mlp(3, [hidden, dim], activation=activation)  # F_t0
        self.head_q = make_mlp(2 * dim, [hidden, 4], activation=activation)
        self.head_t = make_mlp(2 * dim, [hidden, 3], activation=activation)
        if identity_init:
            init_pose_output(self.head_q[-1], self.head_t[-1])

    @float32_region
    def forward(
        self,
        q0: torch.Tensor,
        t0: torch.Tensor,
        q_enc: torch.Tensor,
        t_enc: torch.Tensor,
        has_history: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """q0 (B, 4), t0 (B, 3), Q_enc/T_enc (B, dim), has_history (B,) bool (the MPB holds a
        pose; None: all do) -> q^re (B, 4) unit, t^re (B, 3); ``(q0, t0)`` where there is no
        history. Float32 under autocast (model/precision.py)."""
        if self.mode == "anchored":  # the same MLPs at zero motion, in one batch with the pose
            B = q0.shape[0]
            q_id = torch.zeros_like(q0)
            q_id[:, 0] = 1.0
            q2 = quat_normalize(self.head_q(torch.cat([self.encode_q(torch.cat([q0, q_id])), q_enc.repeat(2, 1)], -1)))
            t2 = self.head_t(torch.cat([self.encode_t(torch.cat([t0, torch.zeros_like(t0)])), t_enc.repeat(2, 1)], -1))
            q = quat_multiply(q2[:B], quat_conjugate(q2[B:]))  # (B, 4) dq
            t = t2[:B] - t2[B:]  # (B, 3) dt
        else:
            q = quat_normalize(self.head_q(torch.cat([self.encode_q(q0), q_enc], -1)))
            t = self.head_t(torch.cat([self.encode_t(t0), t_enc], -1))
        if self.mode in ("residual", "anchored"):
            q, t = qt_compose(q, t, q0, t0)
            q = quat_normalize(q)
        if has_history is not None:
            q = torch.where(has_history[:, None], q, q0)
            t = torch.where(has_history[:, None], t, t0)
        return q, t
