# Table V fusion "query" (the paper model, Sparse Query Fusion); the "none" row is no_sqf.yaml.
extends: ../kitti_paper.yaml
model:
  fusion: query
run:
  name: ablation_fusion_query
