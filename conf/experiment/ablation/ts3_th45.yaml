# Table VI row T_s = 3, T_h = 45.
extends: ../kitti_paper.yaml
model:
  history_len: 45
run:
  name: ablation_ts3_th45
