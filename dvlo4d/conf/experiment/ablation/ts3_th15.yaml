# Table VIII row T_s = 3, T_h = 15 (20 optimizer steps per clip of 60 pairs, as the paper model).
extends: ../kitti_paper.yaml
model:
  history_len: 15
run:
  name: ablation_ts3_th15
