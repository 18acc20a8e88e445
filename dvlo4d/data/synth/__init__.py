"""The synthetic KITTI-layout world (``dvlo4d synth``): procedural streets, a vehicle driving
them, an HDL-64E-like LiDAR and a textured image_2 camera, ray-cast with Embree.

Modules: :mod:`.presets` (sensor presets, sequence styles), :mod:`.terrain`, :mod:`.roads`
(road network, ground map), :mod:`.world` (static scene), :mod:`.vehicles` (cars, traffic),
:mod:`.trajectory` (motion), :mod:`.lidar`, :mod:`.camera`, :mod:`.textures`, :mod:`.raycast`
(Embree, lazily imported), :mod:`.generate` (public API).
"""
from .generate import SynthFrame, SynthSequence, generate_dataset
from .presets import PRESETS, STYLES, get_preset, get_style, style_for

__all__ = ["SynthFrame", "SynthSequence", "generate_dataset", "PRESETS", "STYLES", "get_preset", "get_style",
           "style_for"]
