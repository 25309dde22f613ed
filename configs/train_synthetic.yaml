# Train MVSTER on our synthetic scenes (mvs-recon synth) on a CPU; see docs/training.md.
#   mvs-recon synth data/synth_train --scenes 100 --views 12 --seed 1
#   mvs-recon synth data/synth_val --scenes 8 --views 8 --seed 1000
#   mvs-recon train --config train_synthetic
data:
  kind: synthetic
  root: data/synth_train
  num_views: 3            # reference + 2 sources: the cheapest setting that still learns to aggregate
  crop: [128, 192]        # see docs/training.md for the measured step times behind this choice
  resize_range: [0.55, 1.0]
  random_sources: true
  scale_range: [0.8, 1.25]
  range_margin: 0.15
val:
  root: data/synth_val
  num_views: 5
  crop: [256, 320]
model:
  ndepths: [8, 8, 4, 4]
  mono_weight: 0.0        # the official code's effective value; 0 also skips the mono decoder
optim:
  lr: 0.001
  warmup_steps: 100
  milestones: [0.6, 0.8, 0.9]
train:
  steps: 3000
  batch_size: 2
  out_dir: runs/synth
  checkpoint_every: 200
  log_every: 10
  val_every: 500
  val_samples: 16
  threads: 2
