# Phase 6 (mvster_synth_v4): the whole cascade fine-tuned from v3 with ranges guided onto the truth for
# half of the samples, so that stages 2-4 (which barely refine stage 1 in v3: stage 2 -> 4 moves the
# share of pixels within 1 % of the truth from 38 to 42 %) see ranges that hold the surface; docs/training.md.
#   mvs-recon synth data/synth_v3 --scenes 32 --views 24 --seed 1       (17 finished scenes are used)
#   mvs-recon synth data/synth_v4 --scenes 40 --views 24 --seed 3       (the finished scenes are used)
#   mvs-recon synth data/synth_v3_val --scenes 4 --views 24 --seed 1000
#   data/train_v4/ = links to the synthetic scenes + real_temple, real_sacre_coeur, real_sceaux
#   (mvs-recon pseudo-labels of plane-sweep workspaces; DTU scan24 is the evaluation set, not used)
base: train_synthetic.yaml
data:
  root: data/train_v4
  min_valid: 0.02         # pseudo-labels cover 4-40% of a real image
val:
  root: data/synth_v3_val
  min_valid: 0.1
model:
  init: mvs_pipeline/weights/mvster_synth_v3.pt  # in git history (commit d2f39e9); the next phase starts from v4
  guided_ranges: 0.5
optim:
  lr: 0.0005
  warmup_steps: 20
train:
  steps: 2000
  batch_size: 2
  out_dir: runs/v4
  time_limit_s: 6600      # stop with a checkpoint if the machine is slower than planned
  checkpoint_every: 25
  val_every: 250
  val_samples: 12
  threads: 1
