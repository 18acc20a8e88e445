# DVLO4D at paper size on KITTI with the geometric pose step: conf/experiment/kitti_paper.yaml
# (the paper's network, grid, images, schedule and batch) with these changes (docs/PAPER_SCALE.md
# has the measurements behind each):
#   - model.pose_solver=point_to_plane: each refinement level (l2, l1, l0) takes re-matched
#     point-to-plane Gauss-Newton steps of its warped points onto frame 2's input grid, weighted by
#     the level's learned confidences, with a Geman-McClure kernel (dvlo4d/model/point_to_plane.py)
#     instead of regressing the residual pose with an FC head. Untrained, on kitti-preset pairs, it
#     registers 0.026 deg / 4 mm per pair where the point-to-point step onto soft matches of LiDAR
#     samples leaves 0.40 deg / 0.49 m. The coarsest pose (l3) still comes from the TIU head.
#   - model.solver_iterations=3: three re-matched steps per level (the demo's setting).
#   - model.tiu_update=anchored: the Temporal Update's correction is measured against its own
#     output at zero motion, so it cannot add a constant turn (the demo's setting).
#   - data.augment=false: EfficientLO-Net's per-frame augmentation makes the training targets'
#     yaw spread 2.2 deg (95th percentile 4.5) against 0.33 deg of real turns.
#   - data.crop_radius=120: no range crop (120 m is the HDL-64E's range): far points fix yaw best.
#   - data.reverse_prob=0.5: training clips are played backwards half of the time, so that the
#     sign of the motion cannot be read from one frame.
# Everything else (lr 1e-3, StepLR(13, 0.7), batch 8, T_h = 30, T_s = 3, the finest cost volume on
# frame 2's level-0 features) is the paper's.
# Held-out (docs/PAPER_SCALE.md, 60 CPU minutes, 460 steps, 2 seeds): mean t_rel 3.63 +- 2.03 %
# against KISS-ICP's 2.67 % on the same scans, 0.035 deg rotation error per pair (KISS-ICP 0.038);
# the point-to-point levels before: 24.3 % and 0.32-0.41 deg after 95 minutes.
extends: kitti_paper.yaml
model:
  pose_solver: point_to_plane
  solver_iterations: 3
  tiu_update: anchored
data:
  augment: false
  crop_radius: 120.0
  reverse_prob: 0.5
run:
  name: kitti_solver
