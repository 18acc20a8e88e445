# Table IV row "TIU + CAL, no SQF" (= Table V fusion "none"): LiDAR-only features.
extends: ../kitti_paper.yaml
model:
  fusion: none
run:
  name: ablation_no_sqf
