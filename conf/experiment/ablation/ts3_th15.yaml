# Table VI row T_s = 3, T_h = 15.
extends: ../kitti_paper.yaml
model:
  history_len: 15
run:
  name: ablation_ts3_th15
