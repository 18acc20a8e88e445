# Table VII row "Clustering" [liu2024dvlo]: DVLO's context-cluster local fuser over regions of
# 8 x 27 feature pixels (dvlo4d/model/local_fusion.py ClusterFusion). Everything else as the
# paper model.
extends: ../kitti_paper.yaml
model:
  fusion: clustering
  cluster_region: [8, 27]
run:
  name: ablation_fusion_clustering
