"""Schema of the ``model`` config section. Defaults are the paper size (Section IV-B)."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ModelConfig:
    # point encoder: strides of each level vs the previous one on the 64 x 1800 grid
    strides: list[list[int]] = field(default_factory=lambda: [[4, 8], [2, 2], [2, 2], [1, 2]])
    channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    # ablation switches (Tables IV-VI)
    fusion: str = "query"  # "query" (Sparse Query Fusion) or "none" (LiDAR only)
    use_tiu: bool = True  # Temporal Interaction and Update module
    history_len: int = 30  # T_h: frames in the Memory Feature/Pose Banks
