"""Surface materials: ids stored per triangle, LiDAR reflectance per material.

The ground is one material whose sub-class (grass, sidewalk, asphalt, marking) comes from the
ground map at the hit point (:class:`dvlo4d.data.synth.roads.GroundMap`).
"""

from __future__ import annotations

import numpy as np

GROUND, BRICK, PLASTER, CONCRETE, CAR_PAINT, GLASS, RUBBER, METAL, BARK, FOLIAGE, SIGN, TILE = range(12)
NUM_MATERIALS = 12

# ground sub-classes (values of the ground map)
GRASS, SIDEWALK, ASPHALT, MARKING = range(4)

# LiDAR reflectance at normal incidence, per material; the ground row is unused (see below)
# TILE: the glazed panels of a tunnel's walls and ceiling; one reflectance for every panel (their
# pattern is a colour pattern, not a LiDAR one)
REFLECTANCE = np.array([0.0, 0.32, 0.45, 0.38, 0.55, 0.08, 0.05, 0.5, 0.3, 0.25, 0.9, 0.4], np.float32)
# per ground sub-class
GROUND_REFLECTANCE = np.array([0.42, 0.33, 0.18, 0.8], np.float32)
