"""Datasets: KITTI odometry layout, the synthetic world, clip shards and the datamodule."""
