"""Pair probes: does a trained network measure motion from the pair, or guess it from one frame?

A pose regressor can lower its training loss without registering the two scans at all, by
learning what motion usually goes with what a scene looks like (a street -> its usual speed).
Held-out metrics then look like partial success. Two probes tell the cases apart, each pair
estimated on its own (empty memory banks, so the pose history cannot answer either):

* **identical pair**: frame t given as both the previous and the current frame. The true motion
  is zero; a network that registers says ~0 m, one that guesses says the usual speed.
* **reversed pair**: (t+1, t) instead of (t, t+1). The true motion is the inverse; a network
  that registers flips the sign of its forward motion, one that guesses does not.

Reported against the forward (LiDAR x) motion of the same pairs played normally. The yaw of the
normal and reversed pairs is compared with the truth as well, and identical pairs must not turn: a
scene shows where the road bends, so yaw can be guessed from one frame too (then it keeps its sign
when the pair is reversed), and a network may measure translation long before rotation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from dvlo4d.data.shards import RawClip
from dvlo4d.data.transforms import ClipTransform, collate
from dvlo4d.geometry import quat_to_matrix
from dvlo4d.model.predict import WithNetwork, encode_frame


@dataclass
class PairProbe:
    """Forward motion [m] (LiDAR x; mean over the probed pairs), the mean translation norm of
    identical pairs, and the yaw [deg] of normal, reversed and identical pairs against the truth."""

    pairs: int
    true_forward: float  # ground truth of the normal pairs
    forward: float  # predicted, normal pairs
    reversed_forward: float  # predicted, the same pairs played backwards (truth: about -true_forward)
    identical_translation: float  # predicted |t| for a frame paired with itself (truth: 0)
    forward_corr: float  # correlation of the predicted and true forward motion, normal pairs
    true_yaw_std: float  # [deg] spread of the true yaw (about LiDAR z) of the normal pairs
    yaw_std: float  # [deg] spread of the predicted yaw, normal pairs
    yaw_corr: float  # correlation of the predicted and true yaw, normal pairs
    reversed_yaw_corr: float  # the same, reversed pairs against their true yaw (-yaw): < 0 for a guess
    identical_yaw: float  # [deg] predicted |yaw| for a frame paired with itself (truth: 0)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @property
    def registers(self) -> bool:
        """A rough verdict: reversed pairs move backwards and identical pairs stay put (both within
        half the true forward motion)."""
        half = 0.5 * abs(self.true_forward)
        return self.reversed_forward < -half and self.identical_translation < half

    @property
    def registers_yaw(self) -> bool:
        """Rotation registered: the yaw follows the truth in both orders (correlation > 0.5) and a
        frame paired with itself turns less than half the true spread."""
        return self.yaw_corr > 0.5 and self.reversed_yaw_corr > 0.5 and self.identical_yaw < 0.5 * self.true_yaw_std


def yaw_deg(R: np.ndarray) -> np.ndarray:
    """Rotation about z [deg] of rotation matrices (..., 3, 3) (LiDAR frame: z up)."""
    return np.degrees(np.arctan2(R[..., 1, 0], R[..., 0, 0]))


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two arrays, NaN when either is constant."""
    a, b = a.ravel(), b.ravel()
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


def _single_pair_poses(
    net: Any, frames: list[Any], order: list[tuple[int, int]], batch_size: int, device: torch.device
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted yaw [deg] (len(order), B) and translations (len(order), B, 3) of the pairs
    (previous, current) of ``order``, from the encodings ``frames`` of every frame, each pair with
    empty memory banks."""
    yaws, ts = [], []
    for prev, cur in order:
        out = net.estimate(frames[prev], frames[cur], net.init_memory(batch_size, device))
        yaws.append(yaw_deg(quat_to_matrix(out.q_re).cpu().numpy()))
        ts.append(out.t_re.cpu().numpy())
    return np.stack(yaws), np.stack(ts)


@torch.no_grad()
def probe_pairs(module: WithNetwork, clips: list[RawClip], transform: ClipTransform) -> PairProbe:
    """Run both probes on every pair of ``clips`` (labelled, equal length) with ``module.net``
    (a :class:`~dvlo4d.model.predict.TrainedNetwork` or the LightningModule) in eval mode."""
    if not clips:
        raise ValueError("probe_pairs needs at least one clip")
    net = module.net
    was_training = net.training
    net.eval()
    try:
        device = next(net.parameters()).device
        batch = collate([transform(c) for c in clips], sub_clip_len=1).to(device)
        frames = [encode_frame(net, batch, i) for i in range(batch.pairs + 1)]  # each once
        pairs = range(len(frames) - 1)
        B = len(clips)
        yaw, normal = _single_pair_poses(net, frames, [(i, i + 1) for i in pairs], B, device)
        yaw_back, backwards = _single_pair_poses(net, frames, [(i + 1, i) for i in pairs], B, device)
        yaw_same, same = _single_pair_poses(net, frames, [(i, i) for i in pairs], B, device)
    finally:
        net.train(was_training)
    rel = batch.rel_poses.transpose(0, 1).cpu().numpy()  # (F-1, B, 4, 4)
    truth, true_yaw = rel[..., 0, 3], yaw_deg(rel[..., :3, :3])  # (F-1, B)
    fwd = normal[..., 0]
    return PairProbe(
        pairs=int(truth.size),
        true_forward=float(truth.mean()),
        forward=float(fwd.mean()),
        reversed_forward=float(backwards[..., 0].mean()),
        identical_translation=float(np.linalg.norm(same, axis=-1).mean()),
        forward_corr=correlation(fwd, truth),
        true_yaw_std=float(true_yaw.std()),
        yaw_std=float(yaw.std()),
        yaw_corr=correlation(yaw, true_yaw),
        reversed_yaw_corr=correlation(yaw_back, -true_yaw),
        identical_yaw=float(np.abs(yaw_same).mean()),
    )
