"""Presets (sensor sizes) and sequence styles (world character) of the synthetic world.

A *preset* fixes the sensors: ``kitti`` models the HDL-64E and KITTI's 1241 x 376 image_2;
``tiny`` scales beams, columns and pixels down (same fields of view) for tests, demos and CPU
training. A *style* fixes the character of one sequence (density of buildings, trees, turns,
speeds, traffic); every sequence id gets one of the styles, see :func:`style_for`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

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
class Preset:
    name: str
    lidar: LidarSpec
    camera: CameraSpec
    default_frames: int
    ground_cell: float  # ground mesh cell [m]
    ground_margin: float  # ground is meshed this far from any road [m]
    straight_scale: float  # scales the straight road lengths (short = more turns)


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
    Style("urban", 0.85, (8.0, 22.0), (0.5, 2.5), 25.0, 28.0, 0.6, 0.55, (35.0, 110.0), 0.65, 0.5, 0.5,
          (6.0, 12.0), 1.2, True),
    Style("suburban", 0.55, (5.0, 9.0), (1.0, 5.0), 9.0, 35.0, 0.8, 0.3, (40.0, 130.0), 0.45, 0.4, 0.35,
          (7.0, 13.0), 0.6, False),
    Style("boulevard", 0.65, (10.0, 28.0), (0.5, 3.0), 12.0, 22.0, 0.5, 0.4, (60.0, 180.0), 0.3, 0.5, 0.25,
          (9.0, 15.0), 1.5, True),
)

PRESETS: dict[str, Preset] = {
    "kitti": Preset("kitti", LidarSpec(), CameraSpec(), default_frames=500, ground_cell=2.0,
                    ground_margin=70.0, straight_scale=1.0),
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


def get_preset(name: str) -> Preset:
    """The preset called ``name``; an unknown name is an error listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise DVLO4DError(f"unknown synth preset {name!r} (known: {', '.join(sorted(PRESETS))})") from None


def get_style(name: str) -> Style:
    """The style called ``name``; an unknown name is an error listing the known ones."""
    for style in STYLES:
        if style.name == name:
            return style
    raise DVLO4DError(f"unknown synth style {name!r} (known: {', '.join(s.name for s in STYLES)})")


def style_for(seq: str) -> Style:
    """Style of a sequence id: numeric ids cycle urban, suburban, boulevard (00 urban, 01 suburban,
    ...); other ids are mapped by the sum of their character codes."""
    index = int(seq) if seq.isdigit() else sum(seq.encode())
    return STYLES[index % len(STYLES)]
