# DVLO4D at paper size on KITTI with the geometric pose solver: conf/experiment/kitti_paper.yaml
# (the paper's network, grid, images, schedule and batch) with two changes, both measured at paper
# size by `dvlo4d bench registration --preset kitti` (docs/PAPER_SCALE.md):
#   - model.pose_solver=procrustes: each refinement level (l2, l1, l0) takes a weighted
#     point-to-point Gauss-Newton step on its soft correspondences and learned confidences
#     (dvlo4d/model/pose_solver.py) instead of regressing the residual pose with an FC head. On
#     KITTI-size pairs its forward motion follows the truth from the first step (correlation
#     ~0.9, two seeds), where the regression heads start from nothing and were still far behind
#     after the steps a 2-core CPU could give them; the coarsest pose (l3) still comes from the TIU
#     head. Yaw registered on neither path within that budget (docs/PAPER_SCALE.md, diagnosis).
#   - data.reverse_prob=0.5: training clips are played backwards half of the time, so that the
#     sign of the motion cannot be read from one frame (the bench scores reversed pairs too).
# Everything else (solver_iterations 1, fine_cost_target level, lr 1e-3, StepLR(13, 0.7), batch 8)
# is the paper's; the demo's further solver settings (three Gauss-Newton steps per level, the
# finest level searching the input grid) are untested at this size.
extends: kitti_paper.yaml
model:
  pose_solver: procrustes
data:
  reverse_prob: 0.5
run:
  name: kitti_solver
