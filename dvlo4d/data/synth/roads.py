"""The road network (a main road the vehicle drives, cross streets, junction stubs) and the
ground map: a raster of ground sub-classes (grass, sidewalk, asphalt, marking) and of the
keep-out areas used to place objects off the roads."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .materials import ASPHALT, GRASS, MARKING, SIDEWALK
from .presets import Style

HALF_WIDTH = 5.0  # road half width [m]: two 3.5 m lanes and a parking strip each side
LANE_OFFSET = 1.75  # lane centre from the road centre line [m]
SIDEWALK_WIDTH = 3.0  # sidewalk width [m]
DS = 0.5  # sample spacing along roads [m]


@dataclass(frozen=True)
class Road:
    """A road centre line sampled every ``DS`` metres: ``xy`` (N, 2), ``heading`` (N,) [rad]."""

    xy: np.ndarray
    heading: np.ndarray

    @property
    def length(self) -> float:
        return DS * (len(self.xy) - 1)

    def at(self, s: np.ndarray, lateral: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points (M, 2) at arc lengths ``s`` (M,) shifted ``lateral`` metres to the left, and
        the road heading (M,) there (linear interpolation between samples)."""
        u = np.clip(np.asarray(s, np.float64) / DS, 0, len(self.xy) - 1)
        i = np.minimum(u.astype(np.int64), len(self.xy) - 2)
        f = (u - i)[:, None]
        xy = self.xy[i] * (1 - f) + self.xy[i + 1] * f
        heading = self.heading[i] * (1 - f[:, 0]) + self.heading[i + 1] * f[:, 0]
        left = np.stack([-np.sin(heading), np.cos(heading)], 1)
        return xy + left * np.asarray(lateral, np.float64).reshape(-1, 1), heading

    def truncated(self, length: float) -> Road:
        n = min(len(self.xy), int(np.ceil(length / DS)) + 1)
        return Road(self.xy[:n], self.heading[:n])


def straight_road(start: np.ndarray, heading: float, length: float) -> Road:
    n = int(np.ceil(length / DS)) + 1
    s = np.arange(n) * DS
    return Road(start + s[:, None] * np.array([np.cos(heading), np.sin(heading)]), np.full(n, heading))


@dataclass(frozen=True)
class RoadNetwork:
    """``main`` is driven by the vehicle; ``side`` roads join it at arc lengths ``junctions``;
    ``stops`` (K,) are arc lengths on the main road where the vehicle stops."""

    main: Road
    side: tuple[Road, ...]
    junctions: tuple[float, ...]
    stops: np.ndarray

    @property
    def roads(self) -> tuple[Road, ...]:
        return (self.main, *self.side)

    def truncated(self, length: float) -> RoadNetwork:
        """The network with the main road cut at ``length`` metres (and the side roads beyond dropped)."""
        keep = [i for i, s in enumerate(self.junctions) if s < length]
        return RoadNetwork(
            self.main.truncated(length),
            tuple(self.side[i] for i in keep),
            tuple(self.junctions[i] for i in keep),
            self.stops[self.stops < length],
        )


def _integrate(curvature: np.ndarray, heading0: float) -> Road:
    """A centre line from per-sample curvature (N,) [1/m], starting at the origin."""
    heading = heading0 + np.concatenate([[0.0], np.cumsum(curvature[:-1]) * DS])
    mid = heading[:-1] + 0.5 * np.diff(heading)
    steps = np.stack([np.cos(mid), np.sin(mid)], 1) * DS
    return Road(np.concatenate([[[0.0, 0.0]], np.cumsum(steps, 0)]), heading)


def make_network(rng: np.random.Generator, length: float, style: Style, straight_scale: float) -> RoadNetwork:
    """A main road of at least ``length`` metres: straights, 90-degree turns at junctions (with a
    stub road straight on) and gentle curves, both directions; cross streets on straights."""
    curv: list[np.ndarray] = []
    junctions: list[tuple[float, str]] = []  # (arc length, "cross" | "turn")
    total = 0.0
    while total < length:
        straight = rng.uniform(*style.straight) * straight_scale
        curv.append(np.zeros(int(straight / DS)))
        if straight > 40 and rng.random() < style.cross_street_probability:
            junctions.append((total + straight * rng.uniform(0.4, 0.7), "cross"))
        total += len(curv[-1]) * DS
        side = rng.choice([-1.0, 1.0])
        if rng.random() < style.sharp_turn_probability:
            angle, radius = np.pi / 2, rng.uniform(12.0, 20.0)
            junctions.append((total, "turn"))
        else:
            angle, radius = np.radians(rng.uniform(15.0, 50.0)), rng.uniform(40.0, 120.0)
        n = int(angle * radius / DS)
        curv.append(np.full(n, side * angle / (n * DS)))
        total += n * DS
    main = _integrate(np.concatenate(curv + [np.zeros(1)]), rng.uniform(-np.pi, np.pi))
    side_roads, stops = [], []
    for s, kind in junctions:
        (p,), (h,) = main.at(np.array([s]))
        if kind == "cross":
            half = rng.uniform(30.0, 60.0)
            normal = h + np.pi / 2
            side_roads.append(straight_road(p - half * np.array([np.cos(normal), np.sin(normal)]), normal, 2 * half))
            stop_at = s - HALF_WIDTH - 3.0
        else:
            side_roads.append(straight_road(p, h, rng.uniform(45.0, 70.0)))
            stop_at = s - 3.0
        if stop_at > 20 and rng.random() < style.stop_probability:
            stops.append(stop_at)
    return RoadNetwork(main, tuple(side_roads), tuple(s for s, _ in junctions), np.array(sorted(stops)))


class GroundMap:
    """Rasters over the network's bounding box (+ ``margin``): ground sub-class per cell and the
    masks ``road`` (asphalt), ``lanes`` (driving lanes) and ``keepout`` (asphalt + sidewalk)."""

    def __init__(self, roads: tuple[Road, ...], margin: float, max_cells: float = 12e6):
        pts = np.concatenate([r.xy for r in roads])
        self.origin = pts.min(0) - margin
        extent = pts.max(0) + margin - self.origin
        self.res = max(0.2, float(np.sqrt(extent[0] * extent[1] / max_cells)))
        self.shape = (int(extent[1] / self.res) + 1, int(extent[0] / self.res) + 1)  # (rows, cols)
        self.classes = np.full(self.shape, GRASS, np.uint8)
        self._draw(self.classes, roads, HALF_WIDTH + SIDEWALK_WIDTH, SIDEWALK)
        self._draw(self.classes, roads, HALF_WIDTH, ASPHALT)
        for road in roads:
            self._dashes(road)
        self.road = self.classes >= ASPHALT
        self.keepout = self.classes >= SIDEWALK
        lanes = np.zeros(self.shape, np.uint8)
        self._draw(lanes, roads, LANE_OFFSET + 1.0, 1)
        self.lanes = lanes.astype(bool)

    def _pixels(self, xy: np.ndarray) -> np.ndarray:
        """Fixed-point (3 fractional bits) raster coordinates (N, 2) int32 for cv2."""
        return np.round((xy - self.origin) / self.res * 8).astype(np.int32)

    def _draw(self, image: np.ndarray, roads: tuple[Road, ...], half_width: float, value: int) -> None:
        thickness = max(1, int(round(2 * half_width / self.res)))
        cv2.polylines(image, [self._pixels(r.xy) for r in roads], False, int(value), thickness, cv2.LINE_8, 3)

    def _dashes(self, road: Road) -> None:
        """Dashed centre line: 3 m dashes every 9 m, 0.15 m wide (at least one cell)."""
        s = np.arange(len(road.xy)) * DS
        on = (s % 9.0) < 3.0
        starts = np.flatnonzero(on & ~np.concatenate([[False], on[:-1]]))
        runs = [road.xy[a : a + int(3.0 / DS) + 1] for a in starts]
        runs = [self._pixels(r) for r in runs if len(r) > 1]
        thickness = max(1, int(round(0.15 / self.res)))
        cv2.polylines(self.classes, runs, False, MARKING, thickness, cv2.LINE_8, 3)

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col) indices of points (..., 2), clipped, and whether they were inside."""
        col = np.floor((xy[..., 0] - self.origin[0]) / self.res).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.res).astype(np.int64)
        inside = (row >= 0) & (row < self.shape[0]) & (col >= 0) & (col < self.shape[1])
        return np.clip(row, 0, self.shape[0] - 1), np.clip(col, 0, self.shape[1] - 1), inside

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Ground sub-class (...,) at points (..., 2); grass outside the map."""
        row, col, inside = self.cells(xy)
        return np.where(inside, self.classes[row, col], GRASS)

    def any_in(self, mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """For (M, K, 2) sample points of M objects: whether any of an object's points is in ``mask``."""
        row, col, inside = self.cells(xy)
        return (mask[row, col] & inside).any(axis=-1)
