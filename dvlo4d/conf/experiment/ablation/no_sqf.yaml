# Table VI row "TIU + CAL, no SQF": LiDAR-only features (no image branch, no fusion).
extends: ../kitti_paper.yaml
model:
  fusion: none
run:
  name: ablation_no_sqf
