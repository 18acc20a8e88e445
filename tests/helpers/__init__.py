"""What the tests share that is not a fixture: paths and constants, tiny runs and their callbacks,
small networks and inputs, written KITTI folders, a loopback shard server, damaged shard bytes, the
study's tiny world, and the processes some tests launch (``fault_job``, ``rank_probe``)."""
