# Table VI row "SQF + TIU, no CAL" (= Table VIII row T_s = 1, T_h = 30: the same numbers):
# frame-to-frame loss, one optimizer step per pair (T_s = 1). Compared with the paper model it
# holds equal the clips (T_C = 60 pairs), epochs, batch and pairs seen; it takes 3x the optimizer
# steps (60 per clip instead of 20) with 1 pair per step instead of 3. ts1_th30_equal_steps.yaml
# is the variant that holds steps and pairs per step equal.
extends: ../kitti_paper.yaml
data:
  sub_clip_len: 1
run:
  name: ablation_no_cal
