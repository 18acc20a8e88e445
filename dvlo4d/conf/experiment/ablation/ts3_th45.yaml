# Table VIII row T_s = 3, T_h = 45 (20 optimizer steps per clip of 60 pairs, as the paper model).
extends: ../kitti_paper.yaml
model:
  history_len: 45
run:
  name: ablation_ts3_th45
