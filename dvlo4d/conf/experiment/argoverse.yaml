# DVLO4D on Argoverse-1 tracking (Table II): the paper's network and training, 7 ring cameras.
# The paper gives no Argoverse-specific values; every change from kitti_paper.yaml is [ours]:
#   - Sparse Query Fusion over the N_c = 7 ring cameras (each LiDAR query attends to the
#     cameras its point projects into, dvlo4d/model/fusion.py);
#   - the 1920 x 1200 ring images are resized by 1/4 (480 x 300, projections scaled with them)
#     and padded to 336 x 480, a multiple of the image encoder's total stride 48; at full size
#     seven cameras would be 7 x 23x the pixels of a KITTI image;
#   - the grid's vertical FOV covers the two stacked VLP-32C (about -25..+15 deg). The sweeps are
#     in the ego frame (origin at the rear axle), so elevations are seen from there.
# Shards: dvlo4d shards --argoverse-root DIR --split train --out shards/argoverse_train
#         dvlo4d shards --argoverse-root DIR --split val --kind sequences --out shards/argoverse_val
# Logs of a split are indexed 00.. in log-id order; "Mean on 00-23" = the 24 val logs (docs/DATA.md).
extends: kitti_paper.yaml
model:
  num_cameras: 7
  image_strides: [[2, 3], [1, 2], [1, 2], [1, 2]]  # 336x480 -> 56x80, 28x40, 14x20, 7x10
data:
  train_shards: shards/argoverse_train
  val_shards: shards/argoverse_val
  test_shards: shards/argoverse_val
  train_sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "13", "14", "15",
                    "16", "17", "18", "19", "20", "21", "22", "23", "24", "25", "26", "27", "28", "29", "30", "31",
                    "32", "33", "34", "35", "36", "37", "38", "39", "40", "41", "42", "43", "44", "45", "46", "47",
                    "48", "49", "50", "51", "52", "53", "54", "55", "56", "57", "58", "59", "60", "61", "62", "63", "64"]
  val_sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "13", "14", "15",
                  "16", "17", "18", "19", "20", "21", "22", "23"]
  test_sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "13", "14", "15",
                   "16", "17", "18", "19", "20", "21", "22", "23"]
  fov_up_deg: 15.0
  fov_down_deg: -25.0
  image_scale: 0.25
  image_h: 336
  image_w: 480
run:
  name: argoverse
