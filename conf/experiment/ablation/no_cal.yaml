# Table IV row "SQF + TIU, no CAL": frame-to-frame loss, one optimizer step per pair (T_s = 1).
extends: ../kitti_paper.yaml
data:
  sub_clip_len: 1
run:
  name: ablation_no_cal
