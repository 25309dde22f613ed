# Phase 1 of mvster_synth_v3: the full cascade fine-tuned from v2 on the photo-like synthetic scenes of
# mvs-recon synth (seed 1, 24 views) plus real-photo pseudo-label scenes (mvs-recon pseudo-labels on
# plane-sweep workspaces of the Middlebury temple, Sacre Coeur and Sceaux castle); docs/training.md.
#   mvs-recon synth data/synth_v3 --scenes 32 --views 24 --seed 1       (17 finished scenes were used)
#   mvs-recon synth data/synth_v3_val --scenes 4 --views 24 --seed 1000
#   data/train_v3/ = links to the synthetic scenes + real_temple, real_sacre_coeur, real_sceaux
base: train_synthetic.yaml
data:
  root: data/train_v3
  min_valid: 0.02         # pseudo-labels cover 4-40% of a real image
val:
  root: data/synth_v3_val
  min_valid: 0.1
model:
  init: mvs_pipeline/weights/mvster_synth_v2.pt  # in git history (commit ad28dd5); the next phase starts from v3
  guided_ranges: 0.3      # stages 2-4 also learn where stage 1 is still wrong
optim:
  lr: 0.0003              # fine-tuning from v2
  warmup_steps: 20
train:
  steps: 800
  batch_size: 2
  out_dir: runs/v3_phase1
  checkpoint_every: 25
  val_every: 100
  val_samples: 12
  threads: 1
