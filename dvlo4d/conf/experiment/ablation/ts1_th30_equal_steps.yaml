# Table VIII row T_s = 1, T_h = 30 with the optimizer steps held equal [ours]: frame-to-frame
# loss (T_s = 1, memory detached after every pair) but the gradients of 3 consecutive pairs are
# averaged into one optimizer step, so it takes 20 steps per clip of 3 pairs each, exactly as
# T_s = 3 (kitti_paper.yaml). Holds equal: clips, epochs, batch, pairs seen, optimizer steps,
# pairs per step, T_h. What still differs from T_s = 3 is what CAL itself adds: the gradient
# through the memory banks across the frames of a sub-clip (and the random-K draws).
extends: ../kitti_paper.yaml
data:
  sub_clip_len: 1
optim:
  sub_clips_per_step: 3
run:
  name: ablation_ts1_th30_equal_steps
