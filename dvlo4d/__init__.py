"""DVLO4D: deep visual-LiDAR odometry with sparse spatial-temporal fusion."""

__version__ = "0.1.0"


def __getattr__(name: str):
    """``dvlo4d.Odometry`` without importing torch/Lightning for every ``dvlo4d`` command."""
    if name == "Odometry":
        from dvlo4d.odometry import Odometry

        return Odometry
    raise AttributeError(f"module 'dvlo4d' has no attribute {name!r}")
