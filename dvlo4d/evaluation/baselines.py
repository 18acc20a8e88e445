"""Reference rows of the evaluation table: ``--baselines zero-motion,mean-velocity,kiss-icp``.

``dvlo4d evaluate`` prints the zero-motion and mean-velocity rows by default (``--baselines none``
drops them, ``--baselines all`` adds KISS-ICP).

* ``zero-motion`` and ``mean-velocity`` need only the ground truth (:func:`dvlo4d.evaluation.trajectories.reference_baselines`);
* ``kiss-icp`` is KISS-ICP (Vizzo et al., RA-L 2023), a classical LiDAR odometry, run on the same
  scans the network sees. It is the optional extra ``pip install dvlo4d[baselines]``; without
  the package the row is skipped with one warning line.

KISS-ICP estimates LiDAR poses ``P_t`` (frame 0 = identity, the scanner's frame: KITTI velodyne
x forward, y left, z up), the project's LiDAR convention (docs/ARCHITECTURE.md); the camera-0
trajectory of the table is ``C_t = C_0 @ Tr @ P_t @ inv(Tr)``, as for the network's estimate
(:func:`dvlo4d.evaluation.trajectories.lidar_relative_to_cam_trajectory`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from dvlo4d.errors import ConfigError

BASELINES = ("zero-motion", "mean-velocity", "kiss-icp")
DEFAULT_BASELINES = ("zero-motion", "mean-velocity")  # the bare ``--baselines`` flag
KISS_ICP = "KISS-ICP"  # the row name in the table, metrics.json and the plots


def parse_baselines(spec: str | Sequence[str] | bool | None) -> tuple[str, ...]:
    """The baselines asked for, in :data:`BASELINES` order: ``None``/``False``/``""``/``"none"``
    -> none, ``True`` -> :data:`DEFAULT_BASELINES` (also ``dvlo4d evaluate``'s default), ``"all"``
    -> every one, ``"zero-motion,kiss-icp"`` or a list -> those."""
    if spec is None or spec is False or spec == "" or spec == "none":
        return ()
    if spec is True:
        return DEFAULT_BASELINES
    if spec == "all":
        return BASELINES
    names = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec) if s.strip()]
    unknown = [n for n in names if n not in BASELINES]
    if unknown:
        raise ConfigError(f"--baselines: unknown {', '.join(unknown)}; choose from {','.join(BASELINES)}")
    return tuple(n for n in BASELINES if n in names)


@dataclass(frozen=True)
class KissIcpSettings:
    """KISS-ICP's settings for the demo's scans (measured: 9.02 % mean t_rel on the demo's
    held-out sequences 20/21 with kiss-icp 1.3.0). ``deskew`` off: the synthetic scans (and
    KITTI's published ones) are already motion-compensated."""

    max_range: float = 100.0  # [m]
    min_range: float = 2.0  # [m]
    deskew: bool = False


def kiss_icp_available() -> bool:
    try:
        import kiss_icp  # noqa: F401
    except ImportError:
        return False
    return True


def kiss_icp_poses(scans: Iterable[np.ndarray], settings: KissIcpSettings = KissIcpSettings()) -> np.ndarray:
    """LiDAR poses (N, 4, 4) float64 of scans (each (M, >=3): x, y, z[, intensity]) in order;
    ``P_0 = I``. Raises ImportError without the ``kiss-icp`` package."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import DataConfig, MappingConfig
    from kiss_icp.kiss_icp import KissICP

    data = DataConfig(max_range=settings.max_range, min_range=settings.min_range, deskew=settings.deskew)
    # the voxel size KISS-ICP's own load_config derives from the range: max_range / 100
    odometry = KissICP(KISSConfig(data=data, mapping=MappingConfig(voxel_size=settings.max_range / 100.0)))
    poses = []
    for scan in scans:
        points = np.ascontiguousarray(np.asarray(scan)[:, :3], dtype=np.float64)  # (M, 3)
        odometry.register_frame(points, np.zeros(len(points)))  # timestamps unused without deskew
        poses.append(np.array(odometry.last_pose, dtype=np.float64))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def iter_scans(read, num_frames: int, step: int = 1, chunk: int = 50) -> Iterator[np.ndarray]:
    """Scans of frames ``0, step, 2 step, ...`` (< num_frames) from ``read(first, last)`` (a
    :class:`dvlo4d.evaluation.evaluate.SequenceSource`'s reader), ``chunk`` frames per read."""
    for first in range(0, num_frames, chunk):
        last = min(first + chunk, num_frames) - 1
        clip = read(first, last)
        for i, scan in zip(range(first, last + 1), clip.scans):
            if i % step == 0:
                yield scan
