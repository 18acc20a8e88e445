# DVLO4D at paper size on KITTI (Section IV-B; missing details from EfficientLO-Net and DVLO,
# see dvlo4d/model/config.py). model: owned by the network (issue 5); data/optim/trainer
# sections are added separately. Expects the 64 x 1800 grid and 384 x 1296 padded images.
model:
  strides: [[4, 8], [2, 2], [2, 2], [1, 2]]  # 64x1800 -> 16x225, 8x113, 4x57, 4x29 = 3600/904/228/116 queries
  channels: [16, 32, 64, 128]
  sa_hidden: [[8, 8], [16, 16], [32, 32], [64, 64]]
  sa_windows: [[9, 15], [7, 11], [5, 9], [5, 9]]
  sa_k: [32, 32, 16, 16]
  sa_radius: [0.75, 3.0, 6.0, 12.0]
  wrap_azimuth: true
  image_channels: [16, 32, 64, 128]
  image_strides: [[2, 3], [1, 2], [1, 2], [1, 2]]  # 384x1296 -> 64x216, 32x108, 16x54, 8x27
  fusion: query
  sqf_heads: 4
  sqf_points: 4
  num_cameras: 1
  fusion_max_depth: 70.4
  cost_dim: 64
  cost_hidden: 128
  cost_init_window: [5, 35]
  cost_init_k: 32
  cost_windows: [[11, 41], [7, 25], [5, 15]]
  cost_k: 6
  cost_patch_window: [3, 5]
  cost_patch_k: 4
  cost_radius: [1.0, 2.0, 4.5]
  cost_query_radius: 100.0
  fine_cost_target: level  # level 0 searches frame 2's level 0, as ELO (demo: the input grid)
  up_window: [7, 15]
  up_k: 8
  up_radius: [3.0, 6.0, 9.0]
  head_hidden: 256
  head_dropout: 0.5
  pose_solver: regression  # the paper's FC pose heads (demo: procrustes)
  pose_init: identity  # [ours] pose outputs start at the identity (the paper and ELO leave it to the default init)
  use_tiu: true
  history_len: 30  # T_h
  tiu_dim: 64
  tiu_heads: 4
  tiu_hidden: 256
  tiu_update: residual  # [ours] Eq. 6-7's MLPs correct (q^0, t^0) instead of regressing the pose anew
  tiu_activation: leaky_relu  # [ours] the paper's "MLP" of Eq. 4-7 names no activation; ReLU units died
  activation_checkpointing: false
# Table I training (Section IV-B): sequences 00-06, validation 07-10, 300 epochs, batch 8,
# clips of T_C = 60 pairs split into sub-clips of T_s = 3, T_h = 30 (model.history_len).
data:
  train_shards: shards/kitti_train
  val_shards: shards/kitti_val
  test_shards: shards/kitti_val
  train_sequences: ["00", "01", "02", "03", "04", "05", "06"]
  val_sequences: ["07", "08", "09", "10"]
  test_sequences: ["07", "08", "09", "10"]
  clip_len: 60
  sub_clip_len: 3
  batch_size: 8  # per rank at most; on N GPUs each rank takes 8 / N clips (data.global_batch_size)
  global_batch_size: 8  # the paper's batch 8 (one RTX 4090) on any number of GPUs: 620 optimizer steps per epoch
  num_workers: 8
  grid_h: 64
  grid_w: 1800
  fov_up_deg: 2.0
  fov_down_deg: -24.8
  crop_radius: 30.0
  image_h: 384
  image_w: 1296
  frame_step: 1
  lidar_noise_sigma: 0.0
  augment: true
loss:
  alpha: [1.6, 0.8, 0.4, 0.8]  # as printed; EfficientLO-Net/PWCLO-Net/DVLO code use 0.2 for the last
  beta: 0.8
  k_t_init: 0.0
  k_q_init: -2.5
optim:
  lr: 1.0e-3
  betas: [0.9, 0.999]
  weight_decay: 1.0e-4
  decay_every_epochs: 13
  decay_factor: 0.7
  min_lr: 1.0e-5
  lr_scaling: none  # a bigger global batch keeps lr 1e-3 unless linear or sqrt is chosen
  base_batch_size: 8
trainer:
  max_epochs: 300
  accelerator: gpu
  devices: 1
  precision: 32-true
run:
  name: kitti_paper
