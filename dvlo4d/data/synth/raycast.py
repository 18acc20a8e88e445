"""Ray casting with Embree (``embreex``), imported lazily: it is the optional ``synth`` extra.

Embree's single-ray queries are deterministic: the same rays against the same scene give the
same hits, and ``embreex`` traces them one after another on one thread, so nothing is reordered.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from dvlo4d.errors import DVLO4DError

from .mesh import TriMesh

_EMBREE: dict[str, ModuleType | object] = {}


def _embree() -> dict[str, ModuleType | object]:
    """The embreex modules and one shared device (created on first use)."""
    if not _EMBREE:
        try:
            from embreex import mesh_construction, rtcore, rtcore_scene
        except ImportError as exc:
            raise DVLO4DError(
                f"the synthetic world needs the Embree ray caster ({exc}); install it with "
                "`pip install dvlo4d[synth]` (or `pip install embreex`)"
            ) from None
        _EMBREE.update(mesh=mesh_construction, scene=rtcore_scene, device=rtcore.EmbreeDevice())
    return _EMBREE


@dataclass
class Hits:
    """Closest hits of N rays: ``t`` (N,) ray parameter (inf = miss), unit ``normal`` (N, 3) facing
    the ray, ``material`` uint8 (N,), ``colour`` uint8 (N, 3)."""

    t: np.ndarray
    normal: np.ndarray
    material: np.ndarray
    colour: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)

    def update(self, rays: np.ndarray, other: Hits) -> None:
        """Keep, for the rays ``rays`` (K,) indices, the closer of this hit and ``other`` (K rays)."""
        closer = other.t < self.t[rays]
        sel, src = rays[closer], np.flatnonzero(closer)
        self.t[sel], self.normal[sel] = other.t[src], other.normal[src]
        self.material[sel], self.colour[sel] = other.material[src], other.colour[src]


def rotate(vectors: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``vectors @ R.T`` for float32 (N, 3) vectors, as element-wise multiply-adds: no BLAS
    threads (which only spin on a busy machine for so thin a product) and bitwise the same on
    every CPU."""
    R = np.asarray(R, np.float32)
    x, y, z = vectors[:, 0], vectors[:, 1], vectors[:, 2]
    out = np.empty(vectors.shape, np.float32)
    for i in range(3):
        out[:, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z
    return out


def dot(vectors: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``vectors @ w`` (N,) for (N, 3) vectors and one (3,) vector, element-wise (see :func:`rotate`)."""
    w = np.asarray(w, vectors.dtype)
    return vectors[:, 0] * w[0] + vectors[:, 1] * w[1] + vectors[:, 2] * w[2]


def rays_near_spheres(origin: np.ndarray, directions: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Indices of the rays from one ``origin`` (3,) along ``directions`` (N, 3) whose direction
    lies inside the cone of any sphere (centres (M, 3), radii (M,)) seen from the origin: the only
    rays that can hit what the spheres enclose."""
    if len(centres) == 0:
        return np.zeros(0, np.int64)
    to_c = centres - origin  # (M, 3)
    dist = np.linalg.norm(to_c, axis=1)
    inside = dist <= radii
    cos_cone = np.where(inside, -1.0, np.sqrt(np.clip(1 - (radii / np.maximum(dist, 1e-9)) ** 2, 0.0, 1.0)))
    length = np.sqrt(np.einsum("ij,ij->i", directions, directions))
    near = np.zeros(len(directions), bool)
    for c, cos in zip(to_c / dist[:, None], cos_cone):
        near |= dot(directions, c) >= cos * length
    return np.flatnonzero(near)


class RayCaster:
    """An Embree scene of one triangle mesh with its per-triangle material and colour."""

    def __init__(self, mesh: TriMesh):
        self.mesh = mesh
        self._scene = None
        tris = mesh.tris.astype(np.float32)
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        self._normals = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        if len(mesh):
            e = _embree()
            self._scene = e["scene"].EmbreeScene(e["device"])
            e["mesh"].TriangleMesh(self._scene, np.ascontiguousarray(tris))

    def cast(self, origin: np.ndarray, directions: np.ndarray) -> Hits:
        """Trace rays from ``origin`` (3,) along ``directions`` (N, 3) (any length; ``t`` is in
        units of the direction's length)."""
        n = len(directions)
        if self._scene is None:
            return Hits(
                np.full(n, np.inf, np.float32),
                np.zeros((n, 3), np.float32),
                np.zeros(n, np.uint8),
                np.zeros((n, 3), np.uint8),
            )
        dirs = np.ascontiguousarray(directions, np.float32)
        org = np.ascontiguousarray(np.broadcast_to(np.asarray(origin, np.float32), (n, 3)))
        out = self._scene.run(org, dirs, output=1)
        prim = out["primID"]
        hit = prim >= 0
        idx = np.where(hit, prim, 0)
        t = np.where(hit, out["tfar"], np.float32(np.inf))
        normal = self._normals[idx]
        flip = np.einsum("ij,ij->i", normal, dirs) > 0
        normal[flip] *= -1  # face the ray
        return Hits(t, normal, self.mesh.material[idx], self.mesh.colour[idx])
