"""Triangle soups with a material and a base colour per triangle, and batched primitives."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# unit cube centred at the origin: 8 corners, 12 outward-wound triangles
_CUBE = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float64)
_CUBE_TRIS = np.array(
    [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
)


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosahedron subdivided once: 42 vertices, 80 triangles."""
    p = (1 + 5**0.5) / 2
    v = [
        [-1, p, 0],
        [1, p, 0],
        [-1, -p, 0],
        [1, -p, 0],
        [0, -1, p],
        [0, 1, p],
        [0, -1, -p],
        [0, 1, -p],
        [p, 0, -1],
        [p, 0, 1],
        [-p, 0, -1],
        [-p, 0, 1],
    ]
    f = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ]
    verts = [np.array(x, np.float64) / np.linalg.norm(x) for x in v]
    mid: dict[tuple[int, int], int] = {}

    def midpoint(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    faces = []
    for a, b, c in f:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.stack(verts), np.array(faces)


_SPHERE, _SPHERE_TRIS = _icosphere()


@dataclass
class TriMesh:
    """``tris`` float32 (T, 3, 3) vertices, ``material`` uint8 (T,), ``colour`` uint8 (T, 3)."""

    tris: np.ndarray
    material: np.ndarray
    colour: np.ndarray

    def __len__(self) -> int:
        return len(self.tris)

    @staticmethod
    def empty() -> TriMesh:
        return TriMesh(np.zeros((0, 3, 3), np.float32), np.zeros(0, np.uint8), np.zeros((0, 3), np.uint8))

    @staticmethod
    def concat(meshes: list[TriMesh]) -> TriMesh:
        meshes = [m for m in meshes if len(m)]
        if not meshes:
            return TriMesh.empty()
        return TriMesh(
            np.concatenate([m.tris for m in meshes]).astype(np.float32),
            np.concatenate([m.material for m in meshes]),
            np.concatenate([m.colour for m in meshes]),
        )


def _per_triangle(values: np.ndarray | int, count: int, per_object: int, width: int | None) -> np.ndarray:
    """Repeat per-object values (M,) or (M, width) for each of ``per_object`` triangles."""
    values = np.asarray(values)
    if width is None:
        return np.broadcast_to(values, (count,)).repeat(per_object).astype(np.uint8)
    return np.broadcast_to(values, (count, width)).repeat(per_object, axis=0).astype(np.uint8)


def _rotate_z(points: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotate (M, K, 3) points of M objects about z by their yaw (M,)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x - s * y, s * x + c * y, points[..., 2]], axis=-1)


def boxes(
    center: np.ndarray, size: np.ndarray, yaw: np.ndarray, material: np.ndarray | int, colour: np.ndarray
) -> TriMesh:
    """M boxes: centres (M, 3), sizes (M, 3) along their own (forward, left, up) axes, yaw (M,)
    about z; material (M,) or scalar, colour (M, 3) or (3,)."""
    m = len(center)
    corners = _rotate_z(_CUBE[None] * size[:, None, :], yaw) + center[:, None, :]  # (M, 8, 3)
    tris = corners[:, _CUBE_TRIS].reshape(-1, 3, 3)  # (M*12, 3, 3)
    return TriMesh(tris.astype(np.float32), _per_triangle(material, m, 12, None), _per_triangle(colour, m, 12, 3))


def blobs(
    center: np.ndarray,
    radius: np.ndarray,
    rng: np.random.Generator,
    material: int,
    colour: np.ndarray,
    jitter: float = 0.25,
) -> TriMesh:
    """M lumpy spheres (tree canopies): centres (M, 3), radii (M, 3) per axis, vertices pushed
    in/out by up to ``jitter`` of the radius."""
    m = len(center)
    scale = 1.0 + rng.uniform(-jitter, jitter, size=(m, len(_SPHERE), 1))
    verts = _SPHERE[None] * scale * radius[:, None, :] + center[:, None, :]  # (M, 42, 3)
    tris = verts[:, _SPHERE_TRIS].reshape(-1, 3, 3)
    k = len(_SPHERE_TRIS)
    return TriMesh(tris.astype(np.float32), _per_triangle(material, m, k, None), _per_triangle(colour, m, k, 3))


def quads(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, material: int, colour) -> TriMesh:
    """Quads a-b-c-d (each (M, 3), in order around the quad) as 2 triangles each."""
    tris = np.stack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)], 1).reshape(-1, 3, 3)
    n = len(tris)
    return TriMesh(
        tris.astype(np.float32),
        np.full(n, material, np.uint8),
        np.broadcast_to(np.asarray(colour, np.uint8), (n, 3)).copy(),
    )
