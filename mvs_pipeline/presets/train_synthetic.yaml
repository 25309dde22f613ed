# Train MVSTER on our synthetic scenes (mvs-recon synth); see docs/training.md.
#   mvs-recon synth data/synth_train --scenes 1000 --views 24 --seed 1
#   mvs-recon synth data/synth_val --scenes 8 --views 24 --seed 1000
#   mvs-recon train --config train_synthetic
data:
  kind: synthetic
  root: data/synth_train
  num_views: 3            # reference + 2 sources: the cheapest setting that still learns to aggregate
  crop: [256, 320]        # stage-1 maps 32x40 (128x192 gave 16x24, a 2x3 regulariser bottleneck); ~3x the step time
  resize_range: [1.0, 1.3] # enlarge up to 1.3x so that the crop moves and the scale varies on 256x320 images
  random_sources: true
  max_source_rank: 4      # sources from the best 4 (5-15 degrees away), as inference uses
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
  steps: 520              # ~55 min on a busy 2-core CPU at the old 128x192 crops, ~3x that at 256x320; the schedule scales
  batch_size: 4
  out_dir: runs/synth
  checkpoint_every: 50
  log_every: 5
  val_every: 130
  val_samples: 12
  threads: 1              # measured 2x faster than 2 threads on an oversubscribed 2-core machine
