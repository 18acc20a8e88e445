# Table VI row T_s = 1, T_h = 30 (the same training as no_cal.yaml).
extends: no_cal.yaml
run:
  name: ablation_ts1_th30
