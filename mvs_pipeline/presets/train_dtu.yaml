# The paper's DTU training (MVSNet-preprocessed dtu_training tree), for a machine with a GPU:
#   mvs-recon train --config train_dtu --device cuda
# 5 views, 512x640, robust training (random sources, scale 0.8-1.25), lr 1e-3 halved at 60/80/90 %.
# 10 epochs of 27,097 samples (79 scans x 49 views x 7 lights) at batch 8 ~ 34k steps.
data:
  kind: dtu
  root: data/dtu_training
  scenes: []              # empty = every Rectified/scan*_train found; put the official train list here
  num_views: 5
  crop: [512, 640]
  random_sources: true
  max_source_rank: 10     # the official recipe draws the sources from the best 10
  scale_range: [0.8, 1.25]
  range_margin: 0.0
  interval_scale: 1.06
  augment: {brightness: 0.5, contrast: 0.5, gamma: 0.0, noise_std: 0.0, blur_prob: 0.0, jpeg_prob: 0.0}
model:
  ndepths: [8, 8, 4, 4]
  mono_weight: 0.0
optim:
  lr: 0.001
  warmup_steps: 500
  milestones: [0.6, 0.8, 0.9]
train:
  steps: 34000
  batch_size: 8
  out_dir: runs/dtu
  checkpoint_every: 1000
  val_every: 0
  threads: 8
