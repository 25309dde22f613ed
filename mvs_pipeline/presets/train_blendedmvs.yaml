# Fine-tune on BlendedMVS low-res (768x576, 7 views, as the paper) from DTU or synthetic weights:
#   mvs-recon train --config train_blendedmvs --device cuda
base: train_dtu
data:
  kind: blendedmvs
  root: data/blendedmvs
  num_views: 7
  crop: [576, 768]
  interval_scale: 1.0
model:
  init: runs/dtu/model.pt
train:
  steps: 20000
  batch_size: 4
  out_dir: runs/blendedmvs
