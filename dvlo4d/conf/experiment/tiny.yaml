# Tiny DVLO4D for CPU tests and the demo: the paper's network with small numbers.
# model: owned by the network (issue 5); data/optim/trainer sections are added separately.
# The model section expects a 16 x 256 grid (data.grid_h/grid_w) and 64 x 192 images
# (data.image_h/image_w); model.fov_* follows data.fov_* (dvlo4d/config/__init__.py).
model:
  strides: [[2, 4], [2, 2], [1, 2], [1, 2]]  # 16x256 -> 8x64, 4x32, 4x16, 4x8 = 512/128/64/32 queries
  channels: [8, 16, 32, 64]
  sa_hidden: [[4, 4], [8, 8], [16, 16], [32, 32]]
  sa_windows: [[3, 9], [3, 7], [3, 7], [3, 7]]
  sa_k: [8, 8, 8, 8]
  sa_radius: [1.5, 3.0, 6.0, 12.0]
  wrap_azimuth: true
  image_channels: [8, 16, 32, 64]
  image_strides: [[2, 2], [1, 2], [1, 2], [1, 2]]  # 64x192 -> 16x48, 8x24, 4x12, 2x6
  fusion: query
  sqf_heads: 2
  sqf_points: 4
  num_cameras: 1
  fusion_max_depth: 70.4
  cost_dim: 32
  cost_hidden: 32
  cost_init_window: [3, 11]
  cost_init_k: 8
  cost_windows: [[3, 11], [3, 9], [3, 7]]
  cost_k: 4
  cost_patch_window: [3, 5]
  cost_patch_k: 4
  cost_radius: [1.0, 2.0, 4.5]
  cost_query_radius: 100.0
  up_window: [3, 7]
  up_k: 4
  up_radius: [3.0, 6.0, 9.0]
  head_hidden: 64
  head_dropout: 0.5
  pose_init: identity
  use_tiu: true
  history_len: 10
  tiu_dim: 32
  tiu_heads: 4
  tiu_hidden: 64
  tiu_update: residual
  tiu_activation: leaky_relu
  activation_checkpointing: false
data:
  train_shards: shards/synth_tiny_train
  val_shards: shards/synth_tiny_val
  test_shards: shards/synth_tiny_val
  train_sequences: ["00", "01", "02", "03"]
  val_sequences: ["08", "09"]
  test_sequences: ["08", "09"]
  clip_len: 8
  sub_clip_len: 3
  batch_size: 2
  num_workers: 1
  grid_h: 16
  grid_w: 256
  image_h: 64
  image_w: 192
optim:
  decay_every_epochs: 13
trainer:
  max_epochs: 10
  accelerator: cpu
  devices: 1
  log_every_n_steps: 5
  cpu_threads: 1
  checkpoint_every_n_steps: 50
  save_top_k: 1
run:
  name: tiny
