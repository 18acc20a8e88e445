"""A spinning multi-beam LiDAR modelled on the Velodyne HDL-64E.

Beams are spread evenly over the vertical field of view (+2.0 to -24.8 deg for the HDL-64E)
with small per-beam elevation and azimuth calibration offsets; the real sensor's two laser
blocks have slightly different spacings, which we do not model so that every beam keeps its own
row of the 64-row cylindrical grid. A scan is taken at one instant (no motion distortion).
Returns get Gaussian range noise, a range-dependent dropout, min/max range limits and a
reflectance from the material and the incidence angle.
"""

from __future__ import annotations

import numpy as np

from . import materials as mat
from .presets import LidarSpec
from .raycast import Hits, rotate
from .world import World


class Lidar:
    """Ray directions of one revolution and the return model of ``spec``."""

    def __init__(self, spec: LidarSpec, rng: np.random.Generator):
        self.spec = spec
        elevation = np.linspace(spec.fov_up_deg, spec.fov_down_deg, spec.beams)
        elevation = elevation + rng.normal(0.0, spec.beam_offset_deg, spec.beams)
        self.elevation = np.radians(elevation)  # (B,) beam 0 is the top beam
        azimuth = 2 * np.pi * (np.arange(spec.columns) + 0.5) / spec.columns  # (C,) column centres
        azimuth = azimuth[None] + np.radians(rng.normal(0.0, spec.azimuth_offset_deg, spec.beams))[:, None]
        ce = np.cos(self.elevation)[:, None]
        self.directions = (
            np.stack(
                [
                    ce * np.cos(azimuth),
                    ce * np.sin(azimuth),
                    np.broadcast_to(np.sin(self.elevation)[:, None], azimuth.shape),
                ],
                -1,
            )
            .reshape(-1, 3)
            .astype(np.float32)
        )  # (B*C, 3) unit, sensor frame, beam-major

    def rays(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ray origin (3,) and unit float32 directions (B*C, 3) for a sensor ``pose`` (4, 4)."""
        return pose[:3, 3], rotate(self.directions, pose[:3, :3])

    def returns(
        self, hits: Hits, origin: np.ndarray, dirs: np.ndarray, world: World, rng: np.random.Generator
    ) -> np.ndarray:
        """KITTI float32 (N, 4) points x, y, z, reflectance in the sensor frame from the hits of
        the rays ``origin`` (3,), ``dirs`` (B*C, 3) of :meth:`rays`."""
        spec = self.spec
        r = hits.t.astype(np.float64)
        ok = hits.hit & (r > spec.min_range) & (r < spec.max_range)
        idx = np.flatnonzero(ok)
        r = r[idx]
        material = hits.material[idx]
        base = mat.REFLECTANCE[material]
        ground = material == mat.GROUND
        hit_xy = origin[:2] + dirs[idx[ground], :2] * r[ground, None]
        base[ground] = mat.GROUND_REFLECTANCE[world.ground.lookup(hit_xy)]
        cos = np.abs(np.einsum("ij,ij->i", hits.normal[idx], dirs[idx]))
        refl = np.clip(base * (0.3 + 0.7 * cos) + rng.normal(0.0, 0.02, len(idx)), 0.0, 1.0)
        p_drop = spec.dropout * (1 + 3 * (r / spec.max_range) ** 2) + 0.3 * (refl < 0.06)
        keep = rng.random(len(idx)) >= p_drop
        r_noisy = r + rng.normal(0.0, spec.range_noise, len(idx))
        xyz = self.directions[idx] * r_noisy[:, None]
        return np.column_stack([xyz, refl])[keep].astype(np.float32)
