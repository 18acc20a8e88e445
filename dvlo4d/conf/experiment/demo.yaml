# The CPU demo (dvlo4d demo): the tiny DVLO4D network with its training compressed into minutes.
# The network is conf/experiment/tiny.yaml's with two switches of the refinement levels, because
# a 10-minute run on 2 cores sees ~10k frame pairs (~9 epochs of the demo world) instead of the
# paper's 300 epochs (docs/BENCHMARKS.md "The learning curve"; dvlo4d bench registration measures both):
#   - model.pose_solver=point_to_plane: each refinement level registers its points onto the planes
#     of frame 2's input grid (re-matched point-to-plane Gauss-Newton steps weighed by learned
#     confidences, dvlo4d/model/point_to_plane.py) instead of regressing the residual pose with an
#     FC head (the paper's); regression heads need thousands of steps to learn that a turn moves far
#     points further than near ones, and point-to-point steps onto soft matches of LiDAR samples
#     (model.pose_solver=procrustes, the recipe before) are biased toward the sensor's own sampling
#     pattern (0.28 deg of rotation RPE per pair against 0.08: docs/DEMO.md). Three steps per level
#     (model.solver_iterations, each on matches found again);
#   - model.fine_cost_target=input: the finest cost volume searches frame 2's whole 16 x 256 input
#     grid, not its 8 x 64 level 0, which samples the surfaces too sparsely (its embedding feeds
#     the finest level's confidences).
# and two of the Temporal Interaction and Update:
#   - model.history_len=5 (tiny: 10): the demo's clips are 8 pairs and their memory starts empty, so
#     with T_h = 10 the oldest bank slots were never filled in training and always at test; with 5
#     the last sub-clip (pairs 6-8 of a clip) sees full banks, as every pair of a test sequence does;
#   - model.tiu_update=anchored: the Temporal Update's correction less its output at zero motion
#     (dvlo4d/model/temporal.py). With "residual" the trained update added a near-constant turn to
#     every pair (-0.014 / +0.061 deg), and held-out r_rel of the refined pose was 2-6x the finest
#     level's on the world of --seed 1 (docs/DEMO.md).
# The schedule and the data order differ too:
#   - clips played backwards half of the time (data.reverse_prob=0.5; the paper: 0): without it a
#     short run learns the speed and the bend of the road from single frames instead of registering
#     the pair (dvlo4d/evaluation/probe.py: identical and reversed pairs got the usual forward motion and turn);
#   - lr 4e-3 x0.8 every `optim.decay_every_epochs` epochs (1e-5 floor), a pose regressor only gets
#     precise when the lr anneals; the paper's StepLR(13 epochs) never decays in minutes. The demo
#     sets decay_every_epochs to max(1, round(minutes / 20)) (2 cores: ~1 epoch per minute), so
#     `--minutes 60` anneals over its hour as `--minutes 20` over its 20 minutes;
#   - the first 2 epochs hide the memory banks (optim.memory_warmup_epochs): the pose must come
#     from the pair before the TIU may lean on the pose history;
#   - loss weights start nearer their equilibrium (k_t -2.0, k_q -3.5; the paper: 0.0, -2.5; both
#     stay learnable): they move by ~lr per step, far too slowly for a run of a few hundred steps;
#   - no augmentation (few epochs: precision in the real motion range matters more than invariance);
#   - no head dropout, batch 8 on 2 torch threads (1.4x the pairs/s of batch 4 on one thread);
#   - the decoded, projected clips stay in memory (data.cache_mb; ~270 MB for the demo world), read in
#     the training process (num_workers 0): after the first epoch the loader costs next to nothing.
extends: tiny.yaml
model:
  head_dropout: 0.0
  pose_solver: point_to_plane
  fine_cost_target: input
  solver_iterations: 3
  history_len: 5
  tiu_update: anchored
data:
  batch_size: 8
  augment: false
  reverse_prob: 0.5
  cache_mb: 1024
  num_workers: 0
loss:
  k_t_init: -2.0
  k_q_init: -3.5
optim:
  lr: 4.0e-3
  decay_every_epochs: 1
  decay_factor: 0.8
  memory_warmup_epochs: 2
trainer:
  cpu_threads: 0  # the thread rule of dvlo4d/runtime/threads.py (2 threads on a quiet 2-core machine, 1 when it is busy)
run:
  name: demo
