# Table VIII row T_s = 1, T_h = 30: the same training as no_cal.yaml (Table VI's "no CAL" row has
# the same numbers). Holds equal: clips (T_C = 60 pairs), epochs, batch, pairs seen, T_h.
# Differs from T_s = 3: one optimizer step per pair, so 60 steps per clip instead of 20 and
# 1 pair per step instead of 3. For steps held equal see ts1_th30_equal_steps.yaml.
extends: no_cal.yaml
run:
  name: ablation_ts1_th30
