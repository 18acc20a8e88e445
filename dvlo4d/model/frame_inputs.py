"""One frame of the network's input (Section III-A): the cylindrical projection of the scan and,
when the network fuses the camera, the frame's images with their projections (docs/INTERFACES.md)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass(frozen=True)
class FrameInputs:
    """The input of :meth:`dvlo4d.model.network.DVLO4D.encode`.

    grid: (B, 3, H, W) the scan's points on the H x W cylindrical grid (zeros = empty pixel).
    image: (B, N_c, 3, h, w) the frame's normalised images; None for a LiDAR-only network.
    lidar_to_image: (B, N_c, 3, 4) P_rect @ Tr per camera, in the resized image's pixels.
    image_size: (B, N_c, 2) (rows, cols) of the valid image area before padding to (h, w).
    """

    grid: torch.Tensor
    image: torch.Tensor | None = None
    lidar_to_image: torch.Tensor | None = None
    image_size: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.grid.shape[0]

    @property
    def has_images(self) -> bool:
        """Whether the frame holds everything the fusion needs (image, projection, size)."""
        return self.image is not None and self.lidar_to_image is not None and self.image_size is not None

    def to(self, device: torch.device | str) -> FrameInputs:
        """The same frame on ``device``."""
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        return FrameInputs(**{k: None if v is None else v.to(device) for k, v in moved.items()})
