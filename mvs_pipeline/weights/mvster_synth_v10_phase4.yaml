# v3 phase A: stage-1/2 curriculum (train_stages 2: no full- or half-resolution work, ~4x cheaper steps)
base: /work/main/configs/train_synthetic.yaml
data:
  root: /work/train_data/synth_train
val:
  root: /work/train_data/synth_val
model:
  init: /work/train_runs/synth_v2/model.pt
  guided_ranges: 0.5
  train_stages: 2
optim:
  lr: 0.001
  warmup_steps: 30
  milestones: [0.6, 0.8, 0.9]
train:
  steps: 3500
  batch_size: 8
  seed: 3
  out_dir: /work/train_runs/synth_v3a
  checkpoint_every: 100
  log_every: 10
  val_every: 700
  val_samples: 12
  threads: 2
  time_limit_s: 3000
