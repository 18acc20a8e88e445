"""Convolutional image feature pyramid (Section III-A), one image level per LiDAR level.

The paper cites EPNet's "convolutional feature pyramid"; we follow DVLO's form of it
(IRMVLab/DVLO): four blocks conv3x3(stride s1) -> BN -> ReLU -> conv3x3(stride s2),
no residual and nothing after the second conv, channels equal to the LiDAR channels of the level
so that no extra projection is needed. Weights are shared by both frames and all cameras.
"""

from __future__ import annotations

import torch
from torch import nn


class ImageBlock(nn.Module):
    """DVLO ``BasicBlock``: conv3x3(s1) -> BN -> ReLU -> conv3x3(s2)."""

    def __init__(self, in_channels: int, out_channels: int, strides: tuple[int, int] | list[int]) -> None:
        super().__init__()
        s1, s2 = strides
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=s1, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=s2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(torch.relu(self.bn(self.conv1(x))))


class ImageEncoder(nn.Module):
    """The image pyramid: (B, 3, h, w) -> list over levels l0..l3 of (B, C_l, h_l, w_l)."""

    def __init__(self, channels: list[int], strides: list[list[int]]) -> None:
        super().__init__()
        in_ch = [3, *channels[:-1]]
        self.blocks = nn.ModuleList(ImageBlock(a, b, s) for a, b, s in zip(in_ch, channels, strides))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        levels = []
        x = image
        for block in self.blocks:
            x = block(x)
            levels.append(x)
        return levels
