# The CPU demo (dvlo4d demo): the tiny DVLO4D network with its training compressed into minutes.
# The network is conf/experiment/tiny.yaml's; only the schedule differs, because a 10-minute run
# on 2 cores sees ~10k frame pairs (~9 epochs of the demo world) instead of the paper's 300 epochs:
#   - lr 4e-3 x0.6 every epoch (1e-5 after ~12 epochs): a pose regressor only gets precise when the lr anneals
#     (at a constant 2e-3 the quaternion biases move ~0.2 deg of yaw per step, and a 0.5 deg/frame
#     yaw bias alone costs ~50 % t_rel); the paper's StepLR(13 epochs) never decays in 10 minutes;
#   - the first 2 epochs hide the memory banks (optim.memory_warmup_epochs): the pose must come
#     from the pair before the TIU may lean on the pose history;
#   - rotation weighted up: k_q starts at -3.5 (the paper: -2.5; k_q stays learnable), since yaw
#     errors dominate t_rel on the turning demo world;
#   - no augmentation (few epochs: precision in the real motion range matters more than invariance);
#   - no head dropout, batch 8 on 2 torch threads (1.4x the pairs/s of batch 4 on one thread).
extends: tiny.yaml
model:
  head_dropout: 0.0
data:
  batch_size: 8
  augment: false
loss:
  k_q_init: -3.5
optim:
  lr: 4.0e-3
  decay_every_epochs: 1
  decay_factor: 0.6
  memory_warmup_epochs: 2
trainer:
  cpu_threads: 2
run:
  name: demo
