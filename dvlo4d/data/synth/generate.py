"""Synthetic sequences: world, trajectory, LiDAR and camera(s) per sequence id, written in the
KITTI odometry layout (single-camera presets) or the Argoverse-1 tracking layout (multi-camera
presets such as ``ring-tiny``, see :func:`generate_dataset`).

Every random choice of a sequence comes from ``numpy.random.default_rng`` streams derived from
``(seed, sequence id)``, so sequence 03 is the same whether or not 00-02 are generated with it,
and two runs with one seed write byte-identical files.

Argoverse layout (``layout="argoverse"``): one log ``<out>/<split>/synth-<seed>-<seq>/`` per
sequence id, written by :class:`dvlo4d.data.argoverse.ArgoverseLogWriter`. The *ego* frame of the
log is the synthetic LiDAR frame (x forward, y left, z up, at the LiDAR): in real Argoverse the
ego origin is the rear axle and the sweeps are given in that frame; here the two coincide, so the
sweeps are the LiDAR scans as simulated and ``city_SE3_egovehicle`` is the LiDAR's world pose
(:meth:`SynthSequence.world_pose`). Sweeps are stamped at 10 Hz from
``ARGOVERSE_EPOCH_NS`` plus a per-(seed, sequence) start; every camera has one image per sweep,
stamped at the sweep instant plus a deterministic jitter of at most ``IMAGE_JITTER_NS`` (real
ring cameras run at 30 Hz, unsynchronised); the image is nevertheless rendered at the sweep
pose, so it agrees exactly with the sweep.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dvlo4d.data.kitti import KittiSequenceWriter
from dvlo4d.errors import DVLO4DError
from dvlo4d.geometry import lidar_to_cam

from .camera import Camera, kitti_like_calib
from .lidar import Lidar
from .presets import Preset, Style, get_preset, get_style, style_for
from .raycast import Hits, RayCaster, rays_near_spheres
from .roads import make_network
from .terrain import Terrain
from .trajectory import make_trajectory
from .vehicles import Traffic
from .world import build_tunnel, build_world

FRAME_PERIOD = 0.1  # [s], 10 Hz
FRAME_PERIOD_NS = 100_000_000
# streams are spawned by index: appending a name leaves the earlier ones (and the KITTI output) unchanged
_STREAMS = ("terrain", "roads", "motion", "world", "traffic", "lidar", "frames", "times")
ARGOVERSE_EPOCH_NS = 315_966_000_000_000_000  # Argoverse-1 stamps are ~ 3.16e17 ns; logs start after this
IMAGE_JITTER_NS = 8_000_000  # image stamps lie within +-8 ms of their sweep's
LAYOUTS = ("kitti", "argoverse")


@dataclass
class SynthFrame:
    """One simulated frame. ``pose`` (4, 4) is the LiDAR pose relative to frame 0 (P_t).
    ``image``/``depth`` are those of the first camera (image_2, or a rig's first camera);
    ``images``/``depths`` hold every camera's, by camera name."""

    scan: np.ndarray  # float32 (N, 4) x, y, z, reflectance
    image: np.ndarray  # uint8 (H, W, 3) RGB
    depth: np.ndarray  # float32 (H, W) depth along the optical axis, 0 = sky
    pose: np.ndarray
    time: float
    images: dict[str, np.ndarray] = field(default_factory=dict)
    depths: dict[str, np.ndarray] = field(default_factory=dict)


def _streams(seed: int, seq: str) -> dict[str, np.random.Generator]:
    """Independent generators per purpose, from ``(seed, sequence id)``."""
    root = np.random.SeedSequence([int(seed), *seq.encode()])
    return {name: np.random.default_rng(child) for name, child in zip(_STREAMS, root.spawn(len(_STREAMS)))}


class SynthSequence:
    """A simulated sequence: call :meth:`frame` for frame ``i`` (any order; frames are pure
    functions of ``(seed, seq, i)`` and the options). ``style`` overrides the style that the
    sequence id picks (:func:`~dvlo4d.data.synth.presets.style_for`).

    ``cameras`` are the rendered cameras (:class:`~dvlo4d.data.synth.camera.Camera`): image_2 of
    the KITTI-like ``calib`` for single-camera presets, the rig's cameras for multi-camera presets
    (``calib`` is then ``None``); ``camera`` is the first of them."""

    def __init__(
        self,
        preset: str | Preset,
        seq: str,
        frames: int,
        seed: int = 0,
        dynamic_objects: bool | None = None,
        style: str | None = None,
    ):
        self.preset = get_preset(preset) if isinstance(preset, str) else preset
        self.seq, self.frames, self.seed = seq, int(frames), int(seed)
        style = self.preset.style if style is None else style
        self.style: Style = style_for(seq) if style is None else get_style(style)
        self.dynamic = self.style.dynamic_default if dynamic_objects is None else bool(dynamic_objects)
        rng = _streams(self.seed, seq)
        self._frame_seed = int(rng["frames"].integers(2**31))
        self._time_seed = int(rng["times"].integers(2**31))
        start_s, start_ns = int(rng["times"].integers(20_000)), int(rng["times"].integers(10**9))
        self.start_ns = ARGOVERSE_EPOCH_NS + start_s * 10**9 + start_ns  # sweep 0 [ns]
        duration = FRAME_PERIOD * max(self.frames - 1, 0)
        terrain = Terrain(rng["terrain"], amplitude=self.preset.relief)
        network = make_network(
            rng["roads"], self.style.cruise[1] * duration + 150.0, self.style, self.preset.straight_scale
        )
        self.trajectory = make_trajectory(
            network.main, network.stops, terrain, self.style.cruise, self.preset.lidar.height, rng["motion"]
        )
        reach = float(self.trajectory.arc_length(duration)) + self.preset.ground_margin + 30.0
        network = network.truncated(reach)
        self.network = network
        if self.preset.scene == "tunnel":
            self.world = build_tunnel(network.main, terrain, self.preset, rng["world"])
        else:
            self.world = build_world(network, terrain, self.style, self.preset, rng["world"])
        count = int(self.style.moving_per_100m * network.main.length / 100.0) if self.dynamic else 0
        self.traffic = Traffic(rng["traffic"], network.main, terrain, count, duration)
        self.lidar = Lidar(self.preset.lidar, rng["lidar"])
        if self.preset.multi_camera:
            self.calib = None
            self.cameras = [Camera.from_rig(spec) for spec in self.preset.rig]
        else:
            self.calib = kitti_like_calib(self.preset.camera)
            self.cameras = [Camera.from_kitti(self.preset.camera, self.calib)]
        self.camera = self.cameras[0]
        self._static = RayCaster(self.world.mesh)
        self._origin = self.trajectory.pose(0.0)

    def world_pose(self, i: int) -> np.ndarray:
        """Sensor pose (4, 4) of frame ``i`` in world coordinates."""
        return self.trajectory.pose(FRAME_PERIOD * i)

    def sweep_timestamp_ns(self, i: int) -> int:
        """Argoverse timestamp [ns] of sweep ``i``: 10 Hz from this sequence's ``start_ns``."""
        return self.start_ns + FRAME_PERIOD_NS * int(i)

    def image_timestamps_ns(self, i: int) -> dict[str, int]:
        """Argoverse timestamp [ns] of every camera's image of frame ``i``: the sweep's plus a
        deterministic jitter in [-IMAGE_JITTER_NS, IMAGE_JITTER_NS] (the image is rendered at the
        sweep pose all the same)."""
        jitter = np.random.default_rng([self._time_seed, int(i)]).integers(
            -IMAGE_JITTER_NS, IMAGE_JITTER_NS + 1, len(self.cameras)
        )
        t = self.sweep_timestamp_ns(i)
        return {cam.name: t + int(j) for cam, j in zip(self.cameras, jitter)}

    def lidar_pose(self, i: int) -> np.ndarray:
        """P_i: LiDAR pose of frame ``i`` relative to frame 0 (docs/ARCHITECTURE.md, "Frames and conventions")."""
        return np.linalg.solve(self._origin, self.world_pose(i))

    def _cast(
        self, moving: tuple[RayCaster, np.ndarray, np.ndarray], origin: np.ndarray, directions: np.ndarray
    ) -> Hits:
        """Hits in the static world, updated by the moving vehicles for the rays that can reach them."""
        hits = self._static.cast(origin, directions)
        caster, centres, radii = moving
        rays = rays_near_spheres(origin, directions, centres, radii)
        if len(rays):
            hits.update(rays, caster.cast(origin, directions[rays]))
        return hits

    def frame(self, i: int) -> SynthFrame:
        """Simulate frame ``i``: the LiDAR scan and every camera's image at the same instant."""
        pose = self.world_pose(i)
        mesh, centres, radii = self.traffic.mesh_at(FRAME_PERIOD * i, pose[:2, 3], self.preset.lidar.max_range + 30.0)
        moving = (RayCaster(mesh), centres, radii)
        rng = np.random.default_rng([self._frame_seed, i])
        origin, dirs = self.lidar.rays(pose)
        scan = self.lidar.returns(self._cast(moving, origin, dirs), origin, dirs, self.world, rng)
        images, depths = {}, {}
        for camera in self.cameras:
            origin, dirs = camera.rays(pose)
            images[camera.name], depths[camera.name] = camera.image(
                self._cast(moving, origin, dirs), origin, dirs, self.world, self._frame_seed % 9973
            )
        first = self.camera.name
        return SynthFrame(
            scan, images[first], depths[first], np.linalg.solve(self._origin, pose), FRAME_PERIOD * i, images, depths
        )

    def write(self, root: str | os.PathLike, progress: bool = False) -> None:
        """Write all frames in the KITTI layout under ``root`` (cam0 poses, as KITTI)."""
        from tqdm import tqdm

        if self.calib is None:
            raise DVLO4DError(
                f"synth preset {self.preset.name!r} has {len(self.cameras)} cameras; the KITTI layout "
                "holds one image_2: write it in the Argoverse layout (layout='argoverse')"
            )
        Tr = self.calib.Tr
        with KittiSequenceWriter(root, self.seq, self.calib) as writer:
            for i in tqdm(range(self.frames), desc=f"synth {self.seq}", unit="frame", disable=not progress):
                f = self.frame(i)
                writer.add_frame(f.scan, f.image, lidar_to_cam(f.pose, Tr), f.time)

    def write_argoverse(
        self, split_dir: str | os.PathLike, log_id: str | None = None, quality: int = 95, progress: bool = False
    ) -> Path:
        """Write all frames as one Argoverse-1 tracking log ``split_dir/<log_id>/`` (default id
        :func:`argoverse_log_id`) and return its folder. Ego frame = LiDAR frame (module doc)."""
        from tqdm import tqdm

        from dvlo4d.data.argoverse import ArgoverseLogWriter, CameraCalib  # lazily: synth works without it

        log_id = argoverse_log_id(self.seed, self.seq) if log_id is None else log_id
        calibs = [CameraCalib(cam.name, cam.K.copy(), cam.camera_SE3_lidar.copy()) for cam in self.cameras]
        with ArgoverseLogWriter(split_dir, log_id, calibs) as writer:
            for i in tqdm(range(self.frames), desc=f"synth {log_id}", unit="frame", disable=not progress):
                f = self.frame(i)
                writer.add_sweep(self.sweep_timestamp_ns(i), f.scan, self.world_pose(i))
                for name, stamp in self.image_timestamps_ns(i).items():
                    writer.add_image(name, stamp, f.images[name], quality=quality)
        return Path(split_dir) / log_id


def argoverse_log_id(seed: int, seq: str) -> str:
    """Log id of sequence ``seq`` of ``seed`` in the Argoverse layout: ``synth-<seed>-<seq>``."""
    return f"synth-{int(seed)}-{seq}"


def generate_dataset(
    out: str | os.PathLike,
    preset: str = "tiny",
    sequences: list[str] | tuple[str, ...] = ("00",),
    frames: int | None = None,
    seed: int = 0,
    dynamic_objects: bool | None = None,
    style: str | None = None,
    progress: bool = False,
    layout: str = "kitti",
    split: str = "val",
) -> list[Path]:
    """Write synthetic sequences in the KITTI odometry layout (or, with ``layout="argoverse"``,
    as Argoverse-1 tracking logs) and return their folders.

    Args:
        out: root folder; KITTI: gets ``sequences/XX/{velodyne,image_2,calib.txt,times.txt}`` and
            ``poses/XX.txt``; Argoverse: gets ``<split>/synth-<seed>-XX/{lidar,poses,<camera>,
            vehicle_calibration_info.json}`` (one log per id, see the module doc).
        preset: ``"tiny"`` or ``"kitti"`` for the KITTI layout, a multi-camera preset
            (``"ring-tiny"``, ``"ring"``) for the Argoverse layout (see
            :mod:`dvlo4d.data.synth.presets`); any other pairing is an error.
        sequences: two-digit ids (Argoverse: any letters, digits and '-'); each has its own world
            and style, seeded by ``(seed, id)``.
        frames: frames per sequence (default: the preset's).
        dynamic_objects: moving vehicles on/off; ``None`` keeps each style's default.
        style: ``"urban"``, ``"suburban"`` or ``"boulevard"`` for every sequence; ``None`` lets
            each id pick one (00 urban, 01 suburban, 02 boulevard, 03 urban, ...).
        progress: show a tqdm progress bar per sequence.
        layout: ``"kitti"`` or ``"argoverse"``.
        split: Argoverse split folder (``"train1"``, ``"val"``, ...); ignored for KITTI.

    Returns:
        The sequence folders (KITTI) or log folders (Argoverse).
    """
    spec = get_preset(preset)
    if layout not in LAYOUTS:
        raise DVLO4DError(f"unknown synth layout {layout!r} (known: {', '.join(LAYOUTS)})")
    if layout == "kitti" and spec.multi_camera:
        raise DVLO4DError(
            f"synth preset {spec.name!r} has {len(spec.rig)} cameras; the KITTI layout holds one "
            "image_2: use layout 'argoverse' (dvlo4d synth --layout argoverse)"
        )
    if layout == "argoverse":
        if not spec.multi_camera:
            raise DVLO4DError(
                f"the Argoverse layout needs a multi-camera synth preset (ring-tiny, ring), not {spec.name!r}"
            )
        if not re.fullmatch(r"[A-Za-z0-9_-]+", split):
            raise DVLO4DError(f"bad Argoverse split name {split!r} (letters, digits, '_' and '-')")
        bad = [seq for seq in sequences if not re.fullmatch(r"[A-Za-z0-9-]+", seq)]
        if bad:
            raise DVLO4DError(f"bad sequence ids for Argoverse log ids: {bad} (letters, digits and '-')")
    n = spec.default_frames if frames is None else int(frames)
    folders = []
    for seq in sequences:
        sim = SynthSequence(spec, seq, n, seed, dynamic_objects, style)
        if layout == "argoverse":
            folders.append(sim.write_argoverse(Path(out) / split, progress=progress))
        else:
            sim.write(out, progress=progress)
            folders.append(Path(out) / "sequences" / seq)
    return folders
