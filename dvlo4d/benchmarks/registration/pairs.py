"""Training and validation pairs of the three kinds (``moved``, ``real``, ``real-moved``), and
their batches as network inputs.

A pair is (previous frame, current frame, target): the target (4, 4) maps the current frame's
points into the previous frame (docs/INTERFACES.md). A moved frame is a frame seen from a sensor
moved by a random motion ``M`` (yaw U(+-3 deg), x U(+-1.5 m), y U(+-0.3 m)).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from dvlo4d.benchmarks.registration.frames import Frame, Sequence

if TYPE_CHECKING:
    import torch

    from dvlo4d.model.frame_inputs import FrameInputs

KINDS = ("moved", "real", "real-moved")
MAX_YAW_DEG, MAX_X, MAX_Y = 3.0, 1.5, 0.3  # the random motion of a moved pair
VALIDATION_PAIRS = 64


def random_motion(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) a yaw U(+-3 deg) and a translation x U(+-1.5 m), y U(+-0.3 m)."""
    yaw = math.radians(rng.uniform(-MAX_YAW_DEG, MAX_YAW_DEG))
    M = np.eye(4)
    M[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    M[:2, 3] = rng.uniform(-MAX_X, MAX_X), rng.uniform(-MAX_Y, MAX_Y)
    return M


def moved_frame(frame: Frame, M: np.ndarray) -> Frame:
    """``frame`` seen from a sensor moved by ``M``: points ``inv(M) p``, projections ``P M``, so
    that ``M`` maps the moved frame's points back onto the original and every point keeps its pixel."""
    from dvlo4d.data.transforms import apply_transform

    xyz = apply_transform(np.linalg.inv(M), frame.xyz.astype(np.float64)).astype(np.float32)
    return Frame(xyz, frame.image, frame.lidar_to_image @ M, frame.image_size)


def sample_pair(
    kind: str, sequences: list[Sequence], rng: np.random.Generator, reverse_prob: float = 0.5
) -> tuple[Frame, Frame, np.ndarray]:
    """(previous, current, target): the target (4, 4) maps the current frame's points into the
    previous frame (docs/INTERFACES.md)."""
    seq = sequences[rng.integers(len(sequences))]
    if kind == "moved":
        frame = seq.frames[rng.integers(len(seq.frames))]
        M = random_motion(rng)
        return frame, moved_frame(frame, M), M
    if kind not in ("real", "real-moved"):
        raise ValueError(f"pair kind must be one of {KINDS}, got {kind!r}")
    i = int(rng.integers(len(seq.rel)))
    prev, cur, T = seq.frames[i], seq.frames[i + 1], seq.rel[i]
    if rng.random() < reverse_prob:
        prev, cur, T = cur, prev, np.linalg.inv(T)
    if kind == "real-moved":
        M = random_motion(rng)
        cur, T = moved_frame(cur, M), T @ M
    return prev, cur, T


def batch_of(pairs: list[tuple[Frame, Frame, np.ndarray]], cfg: Any) -> tuple[FrameInputs, FrameInputs, torch.Tensor]:
    """Network inputs of the previous and current frames, batched, and the targets (B, 4, 4)."""
    import torch

    from dvlo4d.data.transforms import project_scan
    from dvlo4d.model.frame_inputs import FrameInputs

    d = cfg.data

    def inputs(frames: list[Frame]) -> FrameInputs:
        grids = torch.stack(
            [
                project_scan(f.xyz, int(d.grid_h), int(d.grid_w), float(d.fov_up_deg), float(d.fov_down_deg))
                for f in frames
            ]
        )
        return FrameInputs(
            grids,
            torch.stack([f.image for f in frames]),
            torch.tensor(np.stack([f.lidar_to_image for f in frames]), dtype=torch.float32),
            torch.tensor(np.stack([f.image_size for f in frames]), dtype=torch.int64),
        )

    prev, cur, T = zip(*pairs)
    return inputs(list(prev)), inputs(list(cur)), torch.tensor(np.stack(T), dtype=torch.float32)


def validation_batches(
    kind: str, sequences: list[Sequence], cfg: Any, pairs: int = VALIDATION_PAIRS, seed: int = 123
) -> list:
    """Fixed batches of ``pairs`` validation pairs of ``kind`` (the same for every curve)."""
    rng = np.random.default_rng(seed)
    B = int(cfg.data.batch_size)
    drawn = [sample_pair(kind, sequences, rng) for _ in range(pairs)]
    return [batch_of(drawn[i : i + B], cfg) for i in range(0, pairs, B)]
