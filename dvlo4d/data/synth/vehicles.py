"""Cars: the box model shared by parked and moving vehicles, and the moving traffic."""

from __future__ import annotations

import numpy as np

from . import materials as mat
from .mesh import TriMesh, boxes
from .roads import LANE_OFFSET, Road
from .terrain import Terrain

CAR_PALETTE = np.array(
    [
        [180, 30, 30],
        [30, 60, 150],
        [220, 220, 215],
        [30, 30, 35],
        [120, 125, 130],
        [200, 160, 40],
        [40, 110, 60],
        [150, 150, 160],
    ],
    np.uint8,
)
CAR_LENGTH, CAR_WIDTH = 4.3, 1.8
BOUNDING_RADIUS = 2.6  # sphere around a car, centred 0.8 m over the ground [m]

# parts in the car frame: (centre x, y, z over the ground), size (x, y, z), material
_PARTS = [
    ((0.0, 0.0, 0.68), (CAR_LENGTH, CAR_WIDTH, 0.62), mat.CAR_PAINT),  # body
    ((-0.25, 0.0, 1.24), (2.3, 1.62, 0.52), mat.GLASS),  # cabin
    ((1.35, 0.78, 0.33), (0.64, 0.26, 0.64), mat.RUBBER),  # wheels
    ((1.35, -0.78, 0.33), (0.64, 0.26, 0.64), mat.RUBBER),
    ((-1.35, 0.78, 0.33), (0.64, 0.26, 0.64), mat.RUBBER),
    ((-1.35, -0.78, 0.33), (0.64, 0.26, 0.64), mat.RUBBER),
]


def car_meshes(xy: np.ndarray, yaw: np.ndarray, ground: np.ndarray, colour: np.ndarray) -> TriMesh:
    """M cars at ground positions ``xy`` (M, 2), ``yaw`` (M,), ground height (M,), paint (M, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    parts = []
    for (px, py, pz), size, material in _PARTS:
        centre = np.stack([xy[:, 0] + c * px - s * py, xy[:, 1] + s * px + c * py, ground + pz], 1)
        tint = colour if material == mat.CAR_PAINT else np.array([40, 40, 45], np.uint8)
        parts.append(boxes(centre, np.tile(size, (len(xy), 1)), yaw, material, tint))
    return TriMesh.concat(parts)


class Traffic:
    """Oncoming vehicles on the left lane of the main road, each at constant speed:
    arc length ``s0 - v t``. They never cross the ego lane."""

    def __init__(self, rng: np.random.Generator, road: Road, terrain: Terrain, count: int, duration: float):
        speed = rng.uniform(5.0, 12.0, count)
        self.road, self.terrain = road, terrain
        self.speed = speed
        self.s0 = rng.uniform(0.0, road.length + speed * duration)
        self.colour = CAR_PALETTE[rng.integers(0, len(CAR_PALETTE), count)]

    def mesh_at(self, time: float, centre: np.ndarray, radius: float) -> tuple[TriMesh, np.ndarray, np.ndarray]:
        """The vehicles on the road at ``time`` within ``radius`` metres of ``centre`` (2,): their
        mesh and bounding spheres (centres (M, 3), radii (M,))."""
        s = self.s0 - self.speed * time
        on = (s > 0) & (s < self.road.length)
        xy, heading = self.road.at(s[on], LANE_OFFSET) if on.any() else (np.zeros((0, 2)), np.zeros(0))
        near = np.linalg.norm(xy - centre, axis=1) < radius
        xy, heading = xy[near], heading[near]
        ground = self.terrain.height(xy)
        spheres = np.column_stack([xy, ground + 0.8])
        return (
            car_meshes(xy, heading + np.pi, ground, self.colour[on][near]),
            spheres,
            np.full(len(xy), BOUNDING_RADIUS),
        )
