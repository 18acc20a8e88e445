# Table VII row "Attention" [liu2021swin]: each LiDAR query attends to the dense 7 x 7 window of
# image feature pixels around its projection (dvlo4d/model/local_fusion.py WindowAttentionFusion).
# Everything else (global adaptive fusion, fusion mask, TIU, CAL) as the paper model.
extends: ../kitti_paper.yaml
model:
  fusion: attention
  fusion_window: 7
run:
  name: ablation_fusion_attention
