"""Synthetic KITTI-layout sequences: world, trajectory, LiDAR and camera per sequence id.

Every random choice of a sequence comes from ``numpy.random.default_rng`` streams derived from
``(seed, sequence id)``, so sequence 03 is the same whether or not 00-02 are generated with it,
and two runs with one seed write byte-identical files.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo4d.data.kitti import KittiSequenceWriter
from dvlo4d.geometry import lidar_to_cam

from .camera import Camera, kitti_like_calib
from .lidar import Lidar
from .presets import Preset, Style, get_preset, get_style, style_for
from .raycast import Hits, RayCaster, rays_near_spheres
from .roads import make_network
from .terrain import Terrain
from .trajectory import make_trajectory
from .vehicles import Traffic
from .world import build_world

FRAME_PERIOD = 0.1  # [s], 10 Hz
_STREAMS = ("terrain", "roads", "motion", "world", "traffic", "lidar", "frames")


@dataclass
class SynthFrame:
    """One simulated frame. ``pose`` (4, 4) is the LiDAR pose relative to frame 0 (P_t)."""

    scan: np.ndarray  # float32 (N, 4) x, y, z, reflectance
    image: np.ndarray  # uint8 (H, W, 3) RGB
    depth: np.ndarray  # float32 (H, W) image_2 depth, 0 = sky
    pose: np.ndarray
    time: float


def _streams(seed: int, seq: str) -> dict[str, np.random.Generator]:
    """Independent generators per purpose, from ``(seed, sequence id)``."""
    root = np.random.SeedSequence([int(seed), *seq.encode()])
    return {name: np.random.default_rng(child) for name, child in zip(_STREAMS, root.spawn(len(_STREAMS)))}


class SynthSequence:
    """A simulated sequence: call :meth:`frame` for frame ``i`` (any order; frames are pure
    functions of ``(seed, seq, i)`` and the options). ``style`` overrides the style that the
    sequence id picks (:func:`~dvlo4d.data.synth.presets.style_for`)."""

    def __init__(self, preset: str | Preset, seq: str, frames: int, seed: int = 0,
                 dynamic_objects: bool | None = None, style: str | None = None):
        self.preset = get_preset(preset) if isinstance(preset, str) else preset
        self.seq, self.frames, self.seed = seq, int(frames), int(seed)
        self.style: Style = style_for(seq) if style is None else get_style(style)
        self.dynamic = self.style.dynamic_default if dynamic_objects is None else bool(dynamic_objects)
        rng = _streams(self.seed, seq)
        self._frame_seed = int(rng["frames"].integers(2**31))
        duration = FRAME_PERIOD * max(self.frames - 1, 0)
        terrain = Terrain(rng["terrain"])
        network = make_network(rng["roads"], self.style.cruise[1] * duration + 150.0, self.style,
                               self.preset.straight_scale)
        self.trajectory = make_trajectory(network.main, network.stops, terrain, self.style.cruise,
                                          self.preset.lidar.height, rng["motion"])
        reach = float(self.trajectory.arc_length(duration)) + self.preset.ground_margin + 30.0
        network = network.truncated(reach)
        self.network = network
        self.world = build_world(network, terrain, self.style, self.preset, rng["world"])
        count = int(self.style.moving_per_100m * network.main.length / 100.0) if self.dynamic else 0
        self.traffic = Traffic(rng["traffic"], network.main, terrain, count, duration)
        self.calib = kitti_like_calib(self.preset.camera)
        self.lidar = Lidar(self.preset.lidar, rng["lidar"])
        self.camera = Camera(self.preset.camera, self.calib)
        self._static = RayCaster(self.world.mesh)
        self._origin = self.trajectory.pose(0.0)

    def world_pose(self, i: int) -> np.ndarray:
        """Sensor pose (4, 4) of frame ``i`` in world coordinates."""
        return self.trajectory.pose(FRAME_PERIOD * i)

    def lidar_pose(self, i: int) -> np.ndarray:
        """P_i: LiDAR pose of frame ``i`` relative to frame 0 (DESIGN.md section 2)."""
        return np.linalg.solve(self._origin, self.world_pose(i))

    def _cast(self, moving: tuple[RayCaster, np.ndarray, np.ndarray], origin: np.ndarray,
              directions: np.ndarray) -> Hits:
        """Hits in the static world, updated by the moving vehicles for the rays that can reach them."""
        hits = self._static.cast(origin, directions)
        caster, centres, radii = moving
        rays = rays_near_spheres(origin, directions, centres, radii)
        if len(rays):
            hits.update(rays, caster.cast(origin, directions[rays]))
        return hits

    def frame(self, i: int) -> SynthFrame:
        """Simulate frame ``i``: the LiDAR scan and image_2 at the same instant."""
        pose = self.world_pose(i)
        mesh, centres, radii = self.traffic.mesh_at(FRAME_PERIOD * i, pose[:2, 3], self.preset.lidar.max_range + 30.0)
        moving = (RayCaster(mesh), centres, radii)
        rng = np.random.default_rng([self._frame_seed, i])
        origin, dirs = self.lidar.rays(pose)
        scan = self.lidar.returns(self._cast(moving, origin, dirs), origin, dirs, self.world, rng)
        origin, dirs = self.camera.rays(pose)
        image, depth = self.camera.image(self._cast(moving, origin, dirs), origin, dirs, self.world,
                                         self._frame_seed % 9973)
        return SynthFrame(scan, image, depth, np.linalg.solve(self._origin, pose), FRAME_PERIOD * i)

    def write(self, root: str | os.PathLike, progress: bool = False) -> None:
        """Write all frames in the KITTI layout under ``root`` (cam0 poses, as KITTI)."""
        from tqdm import tqdm

        Tr = self.calib.Tr
        with KittiSequenceWriter(root, self.seq, self.calib) as writer:
            for i in tqdm(range(self.frames), desc=f"synth {self.seq}", unit="frame", disable=not progress):
                f = self.frame(i)
                writer.add_frame(f.scan, f.image, lidar_to_cam(f.pose, Tr), f.time)


def generate_dataset(out: str | os.PathLike, preset: str = "tiny", sequences: list[str] | tuple[str, ...] = ("00",),
                     frames: int | None = None, seed: int = 0, dynamic_objects: bool | None = None,
                     style: str | None = None, progress: bool = False) -> list[Path]:
    """Write synthetic sequences in the KITTI odometry layout and return their folders.

    Args:
        out: root folder; gets ``sequences/XX/{velodyne,image_2,calib.txt,times.txt}`` and
            ``poses/XX.txt``.
        preset: ``"tiny"`` or ``"kitti"`` (see :mod:`dvlo4d.data.synth.presets`).
        sequences: two-digit ids; each has its own world and style, seeded by ``(seed, id)``.
        frames: frames per sequence (default: the preset's).
        dynamic_objects: moving vehicles on/off; ``None`` keeps each style's default.
        style: ``"urban"``, ``"suburban"`` or ``"boulevard"`` for every sequence; ``None`` lets
            each id pick one (00 urban, 01 suburban, 02 boulevard, 03 urban, ...).
        progress: show a tqdm progress bar per sequence.
    """
    spec = get_preset(preset)
    n = spec.default_frames if frames is None else int(frames)
    folders = []
    for seq in sequences:
        SynthSequence(spec, seq, n, seed, dynamic_objects, style).write(out, progress=progress)
        folders.append(Path(out) / "sequences" / seq)
    return folders
