base: train_synthetic
data:
  root: /work/train_data/synth_train
val:
  root: /work/train_data/synth_val
train:
  out_dir: /work/train_runs/synth_v1
  time_limit_s: 3250
