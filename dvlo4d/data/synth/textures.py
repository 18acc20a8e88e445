"""Procedural textures evaluated at 3D hit points, Lambert sun shading, and the sky.

Every surface gets a texture with structure at several scales (bricks, tiles, windows, panel
joints, value noise, fine grain), computed from the world hit point, so image features move
with the scene and carry motion information.
"""

from __future__ import annotations

import numpy as np

from . import materials as mat
from .raycast import dot
from .roads import GroundMap

HORIZON = np.array([0.80, 0.85, 0.90], np.float32)
ZENITH = np.array([0.33, 0.52, 0.80], np.float32)
HAZE = np.array([0.72, 0.76, 0.80], np.float32)
GROUND_COLOURS = np.array([[0.27, 0.42, 0.20], [0.50, 0.49, 0.47], [0.30, 0.30, 0.31], [0.92, 0.92, 0.88]], np.float32)


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) float32 per integer lattice point (any int arrays of one shape)."""
    h = ix.astype(np.uint32) * np.uint32(0x8DA6B343) ^ iy.astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32((seed * 0x2545F491) & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


def value_noise(u: np.ndarray, v: np.ndarray, freq: float, seed: int) -> np.ndarray:
    """Smooth 2D value noise in [0, 1] with features of size ``1 / freq``."""
    x, y = u * freq, v * freq
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    a, b = _hash(ix, iy, seed), _hash(ix + 1, iy, seed)
    c, d = _hash(ix, iy + 1, seed), _hash(ix + 1, iy + 1, seed)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def surface_coords(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D texture coordinates (u, v) of hit points (N, 3) with normals (N, 3): (x, y) on
    horizontal surfaces, (along the surface, z) on the others; and the 'vertical' mask."""
    vertical = np.abs(n[:, 2]) < 0.7
    t = np.stack([-n[:, 1], n[:, 0]], 1)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-6)
    u = np.where(vertical, t[:, 0] * p[:, 0] + t[:, 1] * p[:, 1], p[:, 0])
    v = np.where(vertical, p[:, 2], p[:, 1])
    return u.astype(np.float32), v.astype(np.float32), vertical


def _windows(u: np.ndarray, v: np.ndarray, rgb: np.ndarray, seed: int) -> np.ndarray:
    """Rows of windows (1.6 x 1.5 m, 3.2 m apart, one row per 3 m storey) over a facade."""
    fu, fv = _frac(u / 3.2), _frac(v / 3.0)
    inside = (fu > 0.25) & (fu < 0.75) & (fv > 0.3) & (fv < 0.8)
    frame = inside & ((fu < 0.28) | (fu > 0.72) | (fv < 0.34) | (fv > 0.76) | (np.abs(fu - 0.5) < 0.015))
    glass = 0.15 + 0.35 * _hash(np.floor(u / 3.2).astype(np.int64), np.floor(v / 3.0).astype(np.int64), seed + 7)
    glass_rgb = np.stack([glass * 0.8, glass * 0.9, glass * 1.05], 1)
    out = np.where(inside[:, None], glass_rgb, rgb)
    return np.where(frame[:, None], 0.85, out)


# the glazed panels' colours (linear RGB): every tunnel shows all of them, panel by panel
TILE_PALETTE = np.array([[0.80, 0.78, 0.72], [0.67, 0.71, 0.75], [0.84, 0.75, 0.59], [0.55, 0.60, 0.55]], np.float32)


def _tiles(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    """Albedo (K, 3) of a tunnel's glazed panels: 1.2 x 0.6 m panels in staggered rows, each of
    its own colour (``TILE_PALETTE``) and shade (0.45-1.15, so neighbouring panels differ at
    any image scale), dark joints, stains of a few metres, and a darker band every 12 m (a
    panel's number plate / a lamp niche): the surface is smooth to the LiDAR but shows the motion
    along it to a camera. Every sequence draws from the same colours, so a network trained on a
    few sequences meets no unseen colour on others."""
    row = np.floor(v / 0.6)
    shifted = u + (row % 2) * 0.6
    col = np.floor(shifted / 1.2).astype(np.int64)
    row = row.astype(np.int64)
    joint = (_frac(v / 0.6) < 0.06) | (_frac(shifted / 1.2) < 0.04)
    colour = TILE_PALETTE[(_hash(col, row, seed + 15) * len(TILE_PALETTE)).astype(np.int64)]  # (K, 3)
    panel = 0.45 + 0.7 * _hash(col, row, seed + 13)
    band = np.where(_frac(u / 12.0) < 0.08, 0.55, 1.0)
    stains = 0.75 + 0.5 * value_noise(u, v, 0.35, seed + 14)
    shade = np.where(joint, 0.35, panel) * band * stains
    return np.where(joint[:, None], 0.5, colour) * shade[:, None]


def _material_rgb(m: int, u, v, vertical, base, ground_class, seed) -> np.ndarray:
    """Albedo (K, 3) of K hits of material ``m`` (base colours (K, 3) in [0, 1])."""
    grain = 0.85 + 0.3 * _hash(np.floor(u / 0.04).astype(np.int64), np.floor(v / 0.04).astype(np.int64), seed)
    if m == mat.GROUND:
        rgb = GROUND_COLOURS[ground_class]
        patches = value_noise(u, v, 0.4, seed + 1)
        tiles = (_frac(u / 0.5) < 0.06) | (_frac(v / 0.5) < 0.06)
        shade = np.select(
            [ground_class == mat.GRASS, ground_class == mat.SIDEWALK, ground_class == mat.ASPHALT],
            [0.55 + 0.9 * patches * value_noise(u, v, 3.0, seed + 2), np.where(tiles, 0.65, 1.0), 0.75 + 0.5 * patches],
            1.0,
        )
        return rgb * (shade * grain)[:, None]
    if m == mat.BRICK:
        row = np.floor(v / 0.3)
        shifted = u + (row % 2) * 0.325
        mortar = (_frac(v / 0.3) < 0.1) | (_frac(shifted / 0.65) < 0.05)
        brick = 0.75 + 0.5 * _hash(np.floor(shifted / 0.65).astype(np.int64), row.astype(np.int64), seed + 3)
        rgb = np.where(mortar[:, None], 0.78, base * brick[:, None])
        return np.where(vertical[:, None], _windows(u, v, rgb, seed), rgb)
    if m == mat.PLASTER:
        band = np.where(_frac(v / 3.0) < 0.07, 0.8, 1.0)
        rgb = base * ((0.85 + 0.3 * value_noise(u, v, 1.5, seed + 4)) * band * grain)[:, None]
        return np.where(vertical[:, None], _windows(u, v, rgb, seed), rgb)
    if m == mat.CONCRETE:
        joint = np.where(_frac(u / 2.0) < 0.02, 0.7, 1.0)
        return base * ((0.8 + 0.3 * value_noise(u, v, 1.2, seed + 5)) * joint * grain)[:, None]
    if m == mat.BARK:
        return base * (0.6 + 0.8 * value_noise(u * 6.0, v, 2.0, seed + 6))[:, None]
    if m == mat.FOLIAGE:
        return base * (0.45 + 1.1 * value_noise(u, v, 2.5, seed + 8) * grain)[:, None]
    if m == mat.GLASS:
        return base * (0.9 + 0.4 * value_noise(u, v, 1.0, seed + 9))[:, None]
    if m == mat.TILE:
        return base * _tiles(u, v, seed)
    return base * grain[:, None]


def shade(
    points: np.ndarray,
    normals: np.ndarray,
    material: np.ndarray,
    colour: np.ndarray,
    distance: np.ndarray,
    ground: GroundMap,
    sun: np.ndarray,
    seed: int,
) -> np.ndarray:
    """Linear RGB (N, 3) in [0, 1] of N hits: procedural albedo x (ambient + Lambert sun), with
    distance haze. ``colour`` uint8 (N, 3) is the per-triangle base colour."""
    u, v, vertical = surface_coords(points, normals)
    base = colour.astype(np.float32) * np.float32(1 / 255)
    albedo = np.empty((len(points), 3), np.float32)
    for m in np.flatnonzero(np.bincount(material, minlength=mat.NUM_MATERIALS)):
        idx = np.flatnonzero(material == m)
        gclass = ground.lookup(points[idx, :2]) if m == mat.GROUND else None
        albedo[idx] = _material_rgb(int(m), u[idx], v[idx], vertical[idx], base[idx], gclass, seed)
    haze = 1.0 - np.exp(distance * np.float32(-1 / 350.0))
    light = (0.4 + 0.6 * np.clip(dot(normals, sun), 0.0, None)) * (1.0 - haze)
    return albedo * light[:, None] + HAZE * haze[:, None]


def sky(directions: np.ndarray, seed: int) -> np.ndarray:
    """Sky RGB (N, 3) in [0, 1] for world ray directions (N, 3): a gradient with clouds."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    up = d[:, 2]
    rgb = HORIZON + (ZENITH - HORIZON) * np.clip(up * 2.5, 0.0, 1.0)[:, None]
    h = np.maximum(up, 0.02)
    cu, cv = d[:, 0] / h, d[:, 1] / h
    n = 0.65 * value_noise(cu, cv, 1.2, seed + 11) + 0.35 * value_noise(cu, cv, 4.0, seed + 12)
    cloud = np.clip((n - 0.5) / 0.25, 0.0, 1.0) * np.clip(up * 10.0, 0.0, 1.0)
    rgb = rgb + (0.97 - rgb) * cloud[:, None]
    return np.where((up < 0)[:, None], HAZE, rgb)
