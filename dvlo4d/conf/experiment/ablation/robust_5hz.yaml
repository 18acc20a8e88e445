# Table V setting "5Hz": trained and evaluated on pairs t-2 -> t (shards written with --clip-len 120
# so a clip still has T_C = 60 pairs after frame skipping). Evaluate with --setting 5hz.
extends: ../kitti_paper.yaml
data:
  frame_step: 2
  train_shards: shards/kitti_train_120
run:
  name: robust_5hz
