"""Gentle ground relief: a sum of a few long-wavelength sinusoids (slopes of a few degrees)."""

from __future__ import annotations

import numpy as np


class Terrain:
    """Height field ``z = h(x, y)`` [m] with wavelengths of 60-250 m and a total amplitude of
    about a metre, so the vehicle gets small pitch and roll (up to ~3 deg)."""

    def __init__(self, rng: np.random.Generator, components: int = 4, amplitude: float = 1.2):
        angle = rng.uniform(0, 2 * np.pi, components)
        wavelength = rng.uniform(60.0, 250.0, components)
        k = 2 * np.pi / wavelength
        self.wave = np.stack([np.cos(angle) * k, np.sin(angle) * k], 1)  # (K, 2) wave vectors
        self.amp = rng.uniform(0.3, 1.0, components) * amplitude / components**0.5  # (K,)
        self.phase = rng.uniform(0, 2 * np.pi, components)

    def _angle(self, xy: np.ndarray) -> np.ndarray:
        """Phase (..., K) of every component at points (..., 2), element-wise (no BLAS, so the
        same bits on every CPU)."""
        return xy[..., :1] * self.wave[:, 0] + xy[..., 1:2] * self.wave[:, 1] + self.phase

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Heights (...,) of points (..., 2)."""
        return (np.sin(self._angle(xy)) * self.amp).sum(-1)

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """(dh/dx, dh/dy) (..., 2) of points (..., 2)."""
        c = np.cos(self._angle(xy)) * self.amp  # (..., K)
        return np.stack([(c * self.wave[:, 0]).sum(-1), (c * self.wave[:, 1]).sum(-1)], -1)
