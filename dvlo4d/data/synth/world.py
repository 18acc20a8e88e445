"""The static world: ground relief mesh, curbs, buildings with stepped and pilastered facades,
walls, trees, lamp posts, signs and parked cars along every road (:func:`build_world`, the
``city`` scene); or a road tunnel along the main road (:func:`build_tunnel`, the ``tunnel`` scene).

Objects are placed along each road side and dropped when their footprint touches a keep-out
area of *any* road (so junctions, self-crossings and tight turns stay clear).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import materials as mat
from .mesh import TriMesh, blobs, boxes, quads
from .presets import Preset, Style
from .roads import DS, HALF_WIDTH, SIDEWALK_WIDTH, GroundMap, Road, RoadNetwork
from .terrain import Terrain
from .vehicles import CAR_LENGTH, CAR_PALETTE, CAR_WIDTH, car_meshes

FACADE_PALETTE = np.array(
    [
        [150, 70, 55],
        [170, 90, 60],
        [205, 190, 160],
        [225, 220, 205],
        [160, 160, 165],
        [190, 170, 130],
        [120, 95, 80],
        [200, 210, 215],
        [175, 130, 110],
    ],
    np.uint8,
)
_GRID = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 13), np.linspace(-0.5, 0.5, 9)), -1).reshape(-1, 2)


@dataclass
class World:
    """Static scene: ``mesh``, the ground map, the terrain and a unit ``sun`` direction (3,)."""

    mesh: TriMesh
    ground: GroundMap
    terrain: Terrain
    sun: np.ndarray


@dataclass
class _Boxes:
    """Boxes being collected: footprint centre (x, y), yaw, size (along, across, up), height of the
    bottom over the ground, material and colour."""

    xy: list
    yaw: list
    size: list
    base: list
    material: list
    colour: list

    @staticmethod
    def new() -> _Boxes:
        return _Boxes([], [], [], [], [], [])

    def add(self, xy, yaw, size, base, material, colour) -> None:
        for items, value in zip(
            (self.xy, self.yaw, self.size, self.base, self.material, self.colour),
            (xy, yaw, size, base, material, colour),
        ):
            items.append(value)

    def mesh(self, terrain: Terrain) -> TriMesh:
        if not self.xy:
            return TriMesh.empty()
        xy, size = np.array(self.xy), np.array(self.size)
        centre = np.column_stack([xy, terrain.height(xy) + np.array(self.base) + size[:, 2] / 2])
        return boxes(
            centre, size, np.array(self.yaw), np.array(self.material, np.uint8), np.array(self.colour, np.uint8)
        )


def footprints(xy: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """A 13 x 9 grid of sample points (M, 117, 2) over M oriented rectangles (sizes (M, 2))."""
    local = _GRID[None] * size[:, None, :]  # (M, K, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1) + xy[:, None]


def _clear(ground: GroundMap, mask: np.ndarray, xy, yaw, size) -> bool:
    """Whether one rectangle (centre (2,), yaw, size (2,)) stays out of ``mask``."""
    pts = footprints(np.asarray(xy)[None], np.array([yaw]), np.asarray(size, np.float64)[None])
    return not ground.any_in(mask, pts)[0]


def _place(road: Road, s: float, lateral: float) -> tuple[np.ndarray, float]:
    xy, heading = road.at(np.array([s]), lateral)
    return xy[0], float(heading[0])


def _frontage(road: Road, side: float, rng: np.random.Generator, style: Style, ground: GroundMap, out: _Boxes) -> None:
    """Buildings (1-3 stepped blocks with pilasters each) and walls along one side of a road."""
    front = HALF_WIDTH + SIDEWALK_WIDTH
    s = rng.uniform(0, 6)
    while s < road.length:
        if rng.random() > style.building_density:
            gap = rng.uniform(4.0, 14.0)
            if rng.random() < style.wall_probability:
                xy, h = _place(road, s + gap / 2, side * (front + rng.uniform(0.3, 1.5)))
                if _clear(ground, ground.keepout, xy, h, (gap, 0.6)):
                    material = mat.CONCRETE if rng.random() < 0.6 else mat.BRICK
                    out.add(
                        xy,
                        h,
                        (gap - 0.2, 0.3, rng.uniform(1.0, 2.5) + 0.5),
                        -0.5,
                        material,
                        FACADE_PALETTE[rng.integers(len(FACADE_PALETTE))],
                    )
            s += gap
            continue
        material = mat.BRICK if rng.random() < 0.45 else mat.PLASTER
        colour = FACADE_PALETTE[rng.integers(len(FACADE_PALETTE))]
        depth = rng.uniform(8.0, 16.0)
        setback = rng.uniform(*style.setback)
        for width in rng.uniform(5.0, 12.0, rng.integers(1, 4)):
            step = setback + rng.uniform(0.0, 2.0)  # recess / protrusion of this block
            height = rng.uniform(*style.building_height)
            xy, h = _place(road, s + width / 2, side * (front + step + depth / 2))
            if _clear(ground, ground.keepout, xy, h, (width, depth + 1.0)):
                out.add(xy, h, (width, depth, height + 1.0), -1.0, material, colour)
                for u in np.arange(-width / 2 + 0.4, width / 2, rng.uniform(3.0, 5.0)):
                    pxy, ph = _place(road, s + width / 2 + u, side * (front + step - 0.15))
                    out.add(pxy, ph, (0.45, 0.3, height + 1.0), -1.0, material, colour * 0.85)
            s += width
        s += rng.uniform(0.0, 3.0)


def _furniture(
    road: Road,
    side: float,
    rng: np.random.Generator,
    style: Style,
    ground: GroundMap,
    out: _Boxes,
    canopies: list,
    cars: list,
) -> None:
    """Trees, lamp posts, signs and parked cars along one side of a road."""
    if style.tree_spacing > 0:
        for s in np.cumsum(rng.uniform(0.5, 1.5, int(road.length / style.tree_spacing) + 1) * style.tree_spacing):
            xy, h = _place(road, s, side * (HALF_WIDTH + rng.uniform(1.5, 2.2)))
            if s < road.length and _clear(ground, ground.road, xy, h, (0.8, 0.8)):
                trunk, r = rng.uniform(2.8, 4.0), rng.uniform(1.4, 2.5)
                out.add(xy, h, (0.35, 0.35, trunk + 0.3), -0.3, mat.BARK, (95, 70, 50))
                canopies.append((xy, trunk + 0.7 * r, r))
    for s in np.cumsum(rng.uniform(0.6, 1.4, int(road.length / style.pole_spacing) + 1) * style.pole_spacing):
        lateral = side * (HALF_WIDTH + 0.6)
        xy, h = _place(road, s, lateral)
        if s >= road.length or not _clear(ground, ground.road, xy, h, (0.6, 0.6)):
            continue
        if rng.random() < 0.7:  # lamp post with an arm over the road
            height = rng.uniform(6.0, 8.0)
            out.add(xy, h, (0.2, 0.2, height + 0.3), -0.3, mat.METAL, (110, 115, 120))
            arm, _ = _place(road, s, lateral - side * 0.9)
            out.add(arm, h, (0.12, 1.8, 0.12), height - 0.12, mat.METAL, (110, 115, 120))
            head, _ = _place(road, s, lateral - side * 1.7)
            out.add(head, h, (0.5, 0.3, 0.15), height - 0.3, mat.METAL, (60, 60, 60))
        else:  # traffic sign facing the traffic
            out.add(xy, h, (0.08, 0.08, 2.9), -0.3, mat.METAL, (150, 150, 150))
            out.add(xy, h, (0.05, 0.7, 0.7), 2.0, mat.SIGN, (200, 30, 30) if rng.random() < 0.5 else (30, 60, 180))
    for s in np.arange(rng.uniform(2, 6), road.length - 3, 6.0):
        if rng.random() < style.parked_probability:
            xy, h = _place(road, s, side * (HALF_WIDTH - 1.0))
            if _clear(ground, ground.lanes, xy, h, (CAR_LENGTH, CAR_WIDTH)):
                cars.append(
                    (
                        xy,
                        h + (np.pi if side > 0 and rng.random() < 0.8 else 0.0),
                        CAR_PALETTE[rng.integers(len(CAR_PALETTE))],
                    )
                )


def _curbs(road: Road, ground: GroundMap, terrain: Terrain) -> TriMesh:
    """A curb (0.3 m wide, 0.15 m over the road) along both road edges, interrupted where another road
    joins (the point just behind the curb is asphalt there)."""
    s = np.arange(0.0, road.length, 2 * DS)
    parts = []
    for side in (-1.0, 1.0):
        behind, _ = road.at(s, side * (HALF_WIDTH + 0.45))
        keep = ~ground.road[ground.cells(behind)[:2]]
        piece = keep[:-1] & keep[1:]  # (P,) between samples i, i+1
        if not piece.any():
            continue
        inner, _ = road.at(s, side * HALF_WIDTH)
        outer, _ = road.at(s, side * (HALF_WIDTH + 0.3))
        zi, zo = terrain.height(inner), terrain.height(outer)

        def v(xy, z, dz, a):  # (P, 3) vertices of the kept pieces' end a (0 or 1)
            sel = np.flatnonzero(piece) + a
            return np.column_stack([xy[sel], z[sel] + dz])

        ib0, ib1, it0, it1 = v(inner, zi, -0.1, 0), v(inner, zi, -0.1, 1), v(inner, zi, 0.15, 0), v(inner, zi, 0.15, 1)
        ob0, ob1, ot0, ot1 = v(outer, zo, -0.1, 0), v(outer, zo, -0.1, 1), v(outer, zo, 0.15, 0), v(outer, zo, 0.15, 1)
        colour = (175, 172, 165)
        parts += [
            quads(ib0, ib1, it1, it0, mat.CONCRETE, colour),
            quads(it0, it1, ot1, ot0, mat.CONCRETE, colour),
            quads(ot0, ot1, ob1, ob0, mat.CONCRETE, colour),
        ]
    return TriMesh.concat(parts)


def _ground_mesh(roads: tuple[Road, ...], ground: GroundMap, terrain: Terrain, cell: float, margin: float) -> TriMesh:
    """Terrain triangles on a ``cell``-metre grid, wherever a road is within ``margin`` metres."""
    extent = np.array(ground.shape[::-1]) * ground.res
    nx, ny = (extent / cell).astype(int) + 1
    active = np.zeros((ny, nx), np.uint8)
    pts = [np.round((r.xy - ground.origin) / cell * 8).astype(np.int32) for r in roads]
    cv2.polylines(active, pts, False, 1, max(1, int(2 * margin / cell)), cv2.LINE_8, 3)
    gx, gy = np.meshgrid(np.arange(nx + 1) * cell, np.arange(ny + 1) * cell)
    xy = np.stack([gx, gy], -1) + ground.origin  # (ny+1, nx+1, 2)
    verts = np.concatenate([xy, terrain.height(xy)[..., None]], -1)
    r, c = np.nonzero(active)
    a, b, cc, d = verts[r, c], verts[r, c + 1], verts[r + 1, c + 1], verts[r + 1, c]
    return quads(a, b, cc, d, mat.GROUND, (128, 128, 128))


def build_world(
    network: RoadNetwork, terrain: Terrain, style: Style, preset: Preset, rng: np.random.Generator
) -> World:
    """Everything static around ``network``."""
    ground = GroundMap(network.roads, preset.ground_margin + 5.0)
    out, canopies, cars = _Boxes.new(), [], []
    for road in network.roads:
        for side in (-1.0, 1.0):
            _frontage(road, side, rng, style, ground, out)
            _furniture(road, side, rng, style, ground, out, canopies, cars)
    parts = [
        _ground_mesh(network.roads, ground, terrain, preset.ground_cell, preset.ground_margin),
        TriMesh.concat([_curbs(r, ground, terrain) for r in network.roads]),
        out.mesh(terrain),
    ]
    if canopies:
        xy = np.array([c[0] for c in canopies])
        r = np.array([c[2] for c in canopies])
        centre = np.column_stack([xy, terrain.height(xy) + np.array([c[1] for c in canopies])])
        radius = np.column_stack([r, r, r * rng.uniform(0.8, 1.2, len(r))])
        parts.append(blobs(centre, radius, rng, mat.FOLIAGE, (60, 110, 45)))
    if cars:
        xy = np.array([c[0] for c in cars])
        parts.append(car_meshes(xy, np.array([c[1] for c in cars]), terrain.height(xy), np.array([c[2] for c in cars])))
    azimuth, elevation = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(30.0, 60.0))
    sun = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
    return World(TriMesh.concat(parts), ground, terrain, sun)


TUNNEL_WALL = HALF_WIDTH + 1.5  # the walls' distance from the road's centre line [m]
TUNNEL_HEIGHT = 5.5  # the ceiling over the road's centre line [m]
TUNNEL_BEHIND = 130.0  # the tunnel reaches this far behind the road's start (beyond LiDAR range) [m]
TUNNEL_LIGHT = np.array([0.0, 0.0, 1.0])  # the "sun" of a tunnel: its lamps light the road from above


def _extended_back(road: Road, length: float) -> Road:
    """``road`` with a straight of ``length`` metres before its start (along its first heading)."""
    n = int(np.ceil(length / DS))
    heading = road.heading[0]
    back = road.xy[0] - np.arange(n, 0, -1)[:, None] * DS * np.array([np.cos(heading), np.sin(heading)])
    return Road(np.concatenate([back, road.xy]), np.concatenate([np.full(n, heading), road.heading]))


def build_tunnel(road: Road, terrain: Terrain, preset: Preset, rng: np.random.Generator) -> World:
    """A road tunnel along ``road`` (the ``tunnel`` scene): the road with its curbs and markings,
    two vertical walls ``TUNNEL_WALL`` metres either side of the centre line and a flat ceiling
    ``TUNNEL_HEIGHT`` metres over it, all smooth (a quad per metre of road; the only geometry a
    LiDAR sees change along the track is the road's bends and its gentle relief), faced with
    glazed panels whose colours show the motion to a camera (``materials.TILE``), lit from above
    (``TUNNEL_LIGHT``, the same in every sequence: no sun reaches into a tunnel). The tunnel
    starts ``TUNNEL_BEHIND`` metres before the road does, so no portal is in range. Where the road
    passes under itself the walls leave an opening (no wall across a lane)."""
    tube = _extended_back(road, TUNNEL_BEHIND)
    ground = GroundMap((tube,), TUNNEL_WALL + 10.0)
    s = np.arange(0.0, tube.length, 2 * DS)
    centre, _ = tube.at(s)
    top = terrain.height(centre) + TUNNEL_HEIGHT  # (S,) the ceiling's height
    white = (255, 255, 255)  # the panels' colours come from their texture (textures.TILE_PALETTE)
    parts = []
    edges = []
    for side in (-1.0, 1.0):
        xy, _ = tube.at(s, side * TUNNEL_WALL)
        bottom = np.column_stack([xy, terrain.height(xy) - 0.5])  # (S, 3)
        upper = np.column_stack([xy, top])
        clear = ~ground.road[ground.cells(xy)[:2]]  # (S,) False where another part of the road passes
        keep = np.flatnonzero(clear[:-1] & clear[1:])
        parts.append(quads(bottom[keep], bottom[keep + 1], upper[keep + 1], upper[keep], mat.TILE, white))
        edges.append(upper)
    left, right = edges[1], edges[0]
    parts.append(quads(left[:-1], left[1:], right[1:], right[:-1], mat.TILE, (205, 205, 205)))
    parts += [
        _ground_mesh((tube,), ground, terrain, preset.ground_cell, TUNNEL_WALL + 2 * preset.ground_cell),
        _curbs(tube, ground, terrain),
    ]
    return World(TriMesh.concat(parts), ground, terrain, TUNNEL_LIGHT)
