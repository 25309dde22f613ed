# Train MVSTER on our synthetic scenes (mvs-recon synth) on a CPU; see docs/training.md.
#   mvs-recon synth data/synth_train --scenes 100 --views 12 --seed 1
#   mvs-recon synth data/synth_val --scenes 8 --views 8 --seed 1000
#   mvs-recon train --config train_synthetic
data:
  kind: synthetic
  root: data/synth_train
  num_views: 3            # reference + 2 sources: the cheapest setting that still learns to aggregate
  crop: [128, 192]        # small crops, many samples: see docs/training.md for the measured step times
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
  warmup_steps: 50
  milestones: [0.6, 0.8, 0.9]
train:
  steps: 520              # ~55 min on a busy 2-core CPU; the schedule scales with this
  batch_size: 4
  out_dir: runs/synth
  checkpoint_every: 50
  log_every: 5
  val_every: 130
  val_samples: 12
  threads: 1              # measured 2x faster than 2 threads on an oversubscribed 2-core machine
