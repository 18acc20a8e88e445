"""Presets (sensor sizes) and sequence styles (world character) of the synthetic world.

A *preset* fixes the sensors: ``kitti`` models the HDL-64E and KITTI's 1241 x 376 image_2;
``tiny`` scales beams, columns and pixels down (same fields of view) for tests, demos and CPU
training. The *multi-camera* presets ``ring-tiny`` (the ``tiny`` LiDAR, 7 ring cameras of
96 x 60 px) and ``ring`` (the ``kitti`` LiDAR, 7 ring cameras of 480 x 300 px) replace image_2 by a
rig of Argoverse-1-like ring cameras (:func:`argoverse_ring`) and are written in the Argoverse-1
tracking layout (``generate_dataset(..., layout="argoverse")``).

A *style* fixes the character of one sequence (density of buildings, trees, turns, speeds,
traffic); every sequence id gets one of the styles, see :func:`style_for`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from dvlo4d.errors import DVLO4DError


@dataclass(frozen=True)
class LidarSpec:
    """A spinning multi-beam LiDAR (defaults: Velodyne HDL-64E as mounted on the KITTI car)."""

    beams: int = 64
    columns: int = 2000  # azimuth steps per revolution
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    beam_offset_deg: float = 0.04  # std of the per-beam elevation calibration offsets
    azimuth_offset_deg: float = 0.05  # std of the per-beam azimuth calibration offsets
    min_range: float = 2.5  # [m]
    max_range: float = 120.0  # [m]
    range_noise: float = 0.02  # std of the Gaussian range noise [m]
    dropout: float = 0.02  # probability that a return is lost (grows with range, low reflectance)
    height: float = 1.73  # sensor height over the road [m]


@dataclass(frozen=True)
class CameraSpec:
    """image_2 size; intrinsics are KITTI's scaled to this size (same field of view)."""

    width: int = 1241
    height: int = 376


@dataclass(frozen=True)
class RigCameraSpec:
    """One camera of a multi-camera rig, mounted on the vehicle around the LiDAR.

    The camera looks horizontally along ``yaw_deg`` (about the LiDAR's z axis, counter-clockwise
    from its x axis = forward, so +90 deg looks left), tilted down by ``pitch_deg``. Square pixels:
    the focal length follows from ``hfov_deg`` and ``width``; the principal point is the image
    centre (pixel centres at integer coordinates). Camera frame: x right, y down, z forward.
    """

    name: str
    yaw_deg: float
    hfov_deg: float = 68.0
    width: int = 96
    height: int = 60
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)  # camera centre in the LiDAR frame [m]
    pitch_deg: float = 0.0

    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole intrinsics."""
        f = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        return np.array([[f, 0.0, (self.width - 1) / 2], [0.0, f, (self.height - 1) / 2], [0.0, 0.0, 1.0]])

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.height / self.K[1, 1]))

    @property
    def camera_SE3_lidar(self) -> np.ndarray:
        """(4, 4) LiDAR -> camera transform: ``p_cam = R (p_lidar - mount)``."""
        yaw, pitch = math.radians(self.yaw_deg), math.radians(self.pitch_deg)
        forward = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        down = np.cross(forward, right)
        T = np.eye(4)
        T[:3, :3] = np.stack([right, down, forward])  # rows: the camera axes in LiDAR coordinates
        T[:3, 3] = -T[:3, :3] @ np.asarray(self.mount, np.float64)
        return T


# Argoverse-1's seven ring cameras and the yaws [deg] at which this rig mounts them (Argoverse's
# own: front centre 0, front left/right ~ +-45, side left/right ~ +-95, rear left/right ~ +-152).
RING_YAWS: dict[str, float] = {
    "ring_front_center": 0.0,
    "ring_front_left": 45.0,
    "ring_front_right": -45.0,
    "ring_rear_left": 152.0,
    "ring_rear_right": -152.0,
    "ring_side_left": 95.0,
    "ring_side_right": -95.0,
}


def argoverse_ring(
    width: int, height: int, hfov_deg: float = 68.0, radius: float = 0.15, drop: float = 0.2, pitch_deg: float = 2.0
) -> tuple[RigCameraSpec, ...]:
    """The seven Argoverse-1 ring cameras (in the order of ``argoverse.RING_CAMERAS``), each
    ``width`` x ``height`` px with a horizontal field of view ``hfov_deg``, mounted ``radius``
    metres out from the LiDAR axis along its yaw and ``drop`` metres below the LiDAR, tilted down
    by ``pitch_deg`` (so that the image reaches the LiDAR's lowest beam, -24.8 deg). With the
    default 68 deg neighbouring images overlap by 11-23 deg, so the ring covers 360 deg and
    some points are seen by two cameras."""
    cams = []
    for name, yaw in RING_YAWS.items():
        a = math.radians(yaw)
        mount = (round(radius * math.cos(a), 6), round(radius * math.sin(a), 6), -drop)
        cams.append(RigCameraSpec(name, yaw, hfov_deg, width, height, mount, pitch_deg))
    return tuple(cams)


@dataclass(frozen=True)
class Preset:
    """Sensors and world sizes. ``rig`` empty: one KITTI image_2 of ``camera``'s size (KITTI
    layout); otherwise the cameras of a multi-camera rig (Argoverse layout; ``camera`` is then
    only the size of the first rig camera, kept for code that reports one image size)."""

    name: str
    lidar: LidarSpec
    camera: CameraSpec
    default_frames: int
    ground_cell: float  # ground mesh cell [m]
    ground_margin: float  # ground is meshed this far from any road [m]
    straight_scale: float  # scales the straight road lengths (short = more turns)
    rig: tuple[RigCameraSpec, ...] = ()
    scene: str = "city"  # what lines the roads: "city" (buildings, trees, cars) or "tunnel" (SCENES)
    relief: float = 1.2  # amplitude of the ground relief [m] (dvlo4d.data.synth.terrain.Terrain)
    style: str | None = None  # every sequence's style; None: each id picks one (style_for)

    @property
    def multi_camera(self) -> bool:
        return bool(self.rig)


@dataclass(frozen=True)
class Style:
    """The character of one sequence."""

    name: str
    building_density: float  # fraction of the frontage lined with buildings
    building_height: tuple[float, float]  # [m]
    setback: tuple[float, float]  # facade distance behind the sidewalk [m]
    tree_spacing: float  # mean distance between trees along a sidewalk [m] (0 = none)
    pole_spacing: float  # mean distance between lamp posts / signs [m]
    wall_probability: float  # probability that a gap between buildings has a wall
    parked_probability: float  # probability that a parking slot (6 m) is taken
    straight: tuple[float, float]  # straight road length [m]
    sharp_turn_probability: float  # 90 deg turn at a junction rather than a gentle curve
    cross_street_probability: float  # a straight gets a cross street
    stop_probability: float  # the vehicle stops before a junction
    cruise: tuple[float, float]  # cruise speeds [m/s]
    moving_per_100m: float  # oncoming vehicles per 100 m of road when dynamic objects are on
    dynamic_default: bool  # whether moving vehicles are on unless the caller says otherwise


STYLES: tuple[Style, ...] = (
    Style(
        "urban",
        0.85,
        (8.0, 22.0),
        (0.5, 2.5),
        25.0,
        28.0,
        0.6,
        0.55,
        (35.0, 110.0),
        0.65,
        0.5,
        0.5,
        (6.0, 12.0),
        1.2,
        True,
    ),
    Style(
        "suburban",
        0.55,
        (5.0, 9.0),
        (1.0, 5.0),
        9.0,
        35.0,
        0.8,
        0.3,
        (40.0, 130.0),
        0.45,
        0.4,
        0.35,
        (7.0, 13.0),
        0.6,
        False,
    ),
    Style(
        "boulevard",
        0.65,
        (10.0, 28.0),
        (0.5, 3.0),
        12.0,
        22.0,
        0.5,
        0.4,
        (60.0, 180.0),
        0.3,
        0.5,
        0.25,
        (9.0, 15.0),
        1.5,
        True,
    ),
)

# A road tunnel (the ``tunnel`` preset): gentle curves of 15-50 deg between straights of 80-220 m
# (no junctions, no 90-deg turns, no traffic), cruise speeds changing every 40-200 m between 6 and
# 16 m/s, so that a constant-velocity guess is wrong by up to ~0.15 m per frame while accelerating.
TUNNEL_STYLE = Style(
    "tunnel", 0.0, (0.0, 0.0), (0.0, 0.0), 0.0, 0.0, 0.0, 0.0, (80.0, 220.0), 0.0, 0.0, 0.0, (6.0, 16.0), 0.0, False
)
SCENES = ("city", "tunnel")

PRESETS: dict[str, Preset] = {
    "kitti": Preset(
        "kitti", LidarSpec(), CameraSpec(), default_frames=500, ground_cell=2.0, ground_margin=70.0, straight_scale=1.0
    ),
    "tiny": Preset(
        "tiny",
        replace(LidarSpec(), beams=32, columns=512, beam_offset_deg=0.02, azimuth_offset_deg=0.0),
        CameraSpec(width=192, height=64),
        default_frames=200,
        ground_cell=3.0,
        ground_margin=40.0,
        straight_scale=0.5,
    ),
}
# The tiny sensors in a tunnel (dvlo4d.data.synth.world.build_tunnel): smooth walls and ceiling
# (no geometric feature along the track within LiDAR range, only the bends), textured panels and
# a marked road for the camera, a flatter relief (0.3 m); the walls reach 100 m past the
# trajectory's end (ground_margin), beyond what the walls let the LiDAR see around a bend.
PRESETS["tunnel"] = replace(
    PRESETS["tiny"], name="tunnel", ground_margin=100.0, straight_scale=1.0, scene="tunnel", relief=0.3, style="tunnel"
)
PRESETS["ring-tiny"] = replace(
    PRESETS["tiny"], name="ring-tiny", camera=CameraSpec(96, 60), default_frames=50, rig=argoverse_ring(96, 60)
)
PRESETS["ring"] = replace(
    PRESETS["kitti"], name="ring", camera=CameraSpec(480, 300), default_frames=300, rig=argoverse_ring(480, 300)
)


def get_preset(name: str) -> Preset:
    """The preset called ``name``; an unknown name is an error listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        single = ", ".join(sorted(k for k, p in PRESETS.items() if not p.multi_camera))
        multi = ", ".join(sorted(k for k, p in PRESETS.items() if p.multi_camera))
        raise DVLO4DError(f"unknown synth preset {name!r} (known: {single}; multi-camera: {multi})") from None


def get_style(name: str) -> Style:
    """The style called ``name``; an unknown name is an error listing the known ones."""
    for style in (*STYLES, TUNNEL_STYLE):
        if style.name == name:
            return style
    known = ", ".join(s.name for s in (*STYLES, TUNNEL_STYLE))
    raise DVLO4DError(f"unknown synth style {name!r} (known: {known})")


def style_for(seq: str) -> Style:
    """Style of a sequence id: numeric ids cycle urban, suburban, boulevard (00 urban, 01 suburban,
    ...); other ids are mapped by the sum of their character codes."""
    index = int(seq) if seq.isdigit() else sum(seq.encode())
    return STYLES[index % len(STYLES)]
