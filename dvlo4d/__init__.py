"""DVLO4D: deep visual-LiDAR odometry with sparse spatial-temporal fusion."""
__version__ = "0.1.0"
