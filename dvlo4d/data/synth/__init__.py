"""The synthetic world (``dvlo4d synth``): procedural streets, a vehicle driving them, an
HDL-64E-like LiDAR and a textured image_2 camera (KITTI layout), or a ring of Argoverse-1-like
cameras (multi-camera presets, Argoverse-1 tracking layout), ray-cast with Embree.

Modules: :mod:`.presets` (sensor presets, camera rigs, sequence styles), :mod:`.terrain`,
:mod:`.roads` (road network, ground map), :mod:`.world` (static scene), :mod:`.vehicles` (cars,
traffic), :mod:`.trajectory` (motion), :mod:`.lidar`, :mod:`.camera`, :mod:`.textures`,
:mod:`.raycast` (Embree, lazily imported), :mod:`.generate` (public API).
"""

from .generate import LAYOUTS, SynthFrame, SynthSequence, argoverse_log_id, generate_dataset
from .presets import PRESETS, STYLES, RigCameraSpec, argoverse_ring, get_preset, get_style, style_for

__all__ = [
    "LAYOUTS",
    "SynthFrame",
    "SynthSequence",
    "argoverse_log_id",
    "generate_dataset",
    "PRESETS",
    "STYLES",
    "RigCameraSpec",
    "argoverse_ring",
    "get_preset",
    "get_style",
    "style_for",
]
