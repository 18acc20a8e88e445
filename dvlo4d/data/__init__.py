"""Data: the KITTI odometry and Argoverse-1 layouts, the synthetic world, clip shards (local and
remote) and the datamodule with its datasets."""
