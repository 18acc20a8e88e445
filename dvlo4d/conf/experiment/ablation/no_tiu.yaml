# Table VI row "SQF + CAL, no TIU": coarsest pose from the cost-volume head, no temporal update.
extends: ../kitti_paper.yaml
model:
  use_tiu: false
run:
  name: ablation_no_tiu
