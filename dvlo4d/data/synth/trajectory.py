"""Vehicle motion along the main road: a speed profile with cruise changes, curve slow-downs,
stops and acceleration limits, and the pose as a pure function of time.

The LiDAR is simulated at a single instant per scan (no rolling-shutter motion distortion):
:meth:`Trajectory.pose` gives the sensor pose at the scan time and every ray of that scan
starts there.
"""

from __future__ import annotations

import numpy as np

from .roads import DS, LANE_OFFSET, Road
from .terrain import Terrain

ACCELERATION = 1.5  # [m/s^2]
DECELERATION = 2.5  # [m/s^2]
LATERAL_ACCELERATION = 2.0  # comfortable limit in curves [m/s^2]


def speed_profile(
    road: Road, stops: np.ndarray, cruise: tuple[float, float], rng: np.random.Generator, start_at_rest: bool
) -> np.ndarray:
    """Speed [m/s] (N,) at each road sample: a piecewise-constant cruise speed (changing every
    40-200 m), limited in curves, zero at the stops (and at the start when ``start_at_rest``),
    and reachable with the acceleration and deceleration limits (forward/backward passes)."""
    n = len(road.xy)
    v = np.empty(n)
    i = 0
    while i < n:
        j = min(n, i + int(rng.uniform(40.0, 200.0) / DS))
        v[i:j] = rng.uniform(*cruise)
        i = j
    curvature = np.abs(np.gradient(np.unwrap(road.heading), DS))
    v = np.minimum(v, np.sqrt(LATERAL_ACCELERATION / np.maximum(curvature, 1e-6)))
    v[np.clip(np.round(stops / DS).astype(int), 0, n - 1)] = 0.0
    if start_at_rest:
        v[0] = 0.0
    for k in range(n - 2, -1, -1):
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * DECELERATION * DS))
    for k in range(1, n):
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2 * ACCELERATION * DS))
    return v


class Trajectory:
    """Time -> arc length on the main road (with dwell times at stops) -> 4x4 pose.

    The vehicle drives the right lane; its frame is x forward, y left, z up and is aligned with
    the terrain plane under it (pitch and roll from the relief); the sensor is ``height`` metres
    above the ground."""

    def __init__(self, road: Road, terrain: Terrain, speed: np.ndarray, dwell: np.ndarray, height: float):
        self.road, self.terrain, self.height = road, terrain, height
        dt = 2 * DS / np.maximum(speed[:-1] + speed[1:], 1e-9)  # (N-1,) time per sample step
        t = np.concatenate([[0.0], np.cumsum(dt)])
        s = np.arange(len(speed)) * DS
        stop_idx = np.flatnonzero(speed == 0.0)
        pause = np.zeros(len(speed))
        pause[stop_idx] = dwell  # one dwell time per zero-speed sample
        # knots: each sample arrives at t + earlier pauses and leaves after its own pause
        arrive = t + np.concatenate([[0.0], np.cumsum(pause)[:-1]])
        self._t = np.stack([arrive, arrive + pause], 1).reshape(-1)
        self._s = np.repeat(s, 2)

    def arc_length(self, time: np.ndarray | float) -> np.ndarray:
        """Arc length [m] on the road at ``time`` [s] (clamped to the road's end)."""
        return np.interp(time, self._t, self._s)

    def pose(self, time: float) -> np.ndarray:
        """World pose (4, 4) of the sensor at ``time`` [s]: a pure function of time."""
        (xy,), (heading,) = self.road.at(np.atleast_1d(self.arc_length(time)), -LANE_OFFSET)
        grad = self.terrain.gradient(xy)
        up = np.array([-grad[0], -grad[1], 1.0])
        up /= np.linalg.norm(up)
        forward = np.array([np.cos(heading), np.sin(heading), 0.0])
        forward -= up * (forward @ up)
        forward /= np.linalg.norm(forward)
        left = np.cross(up, forward)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([forward, left, up], 1)
        pose[:3, 3] = [xy[0], xy[1], self.terrain.height(xy) + self.height]
        return pose


def make_trajectory(
    road: Road,
    stops: np.ndarray,
    terrain: Terrain,
    cruise: tuple[float, float],
    height: float,
    rng: np.random.Generator,
) -> Trajectory:
    """A trajectory along ``road`` stopping 1-4 s at each of ``stops``; it starts either at
    cruise speed or from rest (accelerating at once)."""
    speed = speed_profile(road, stops, cruise, rng, start_at_rest=bool(rng.random() < 0.5))
    dwell = rng.uniform(1.0, 4.0, int((speed == 0.0).sum()))
    if speed[0] == 0.0:
        dwell[0] = 0.0
    return Trajectory(road, terrain, speed, dwell, height)
