# Table VII row "Query-based" (the paper model: Sparse Query Fusion, Eq. 1-2). The other rows:
# fusion_attention.yaml, fusion_cnn.yaml, fusion_clustering.yaml (dvlo4d/model/local_fusion.py).
extends: ../kitti_paper.yaml
model:
  fusion: query
run:
  name: ablation_fusion_query
