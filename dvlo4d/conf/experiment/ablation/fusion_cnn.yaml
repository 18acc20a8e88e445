# Table VII row "CNN" [huang2020epnet]: EPNet's LI-Fusion of the image feature sampled at each
# projection (dvlo4d/model/local_fusion.py PointSamplingFusion). Everything else as the paper model.
extends: ../kitti_paper.yaml
model:
  fusion: cnn
run:
  name: ablation_fusion_cnn
