# Phase 8 (mvster_synth_v6): v5 fine-tuned further on the same scenes with a new data order and a lower
# peak learning rate (phase 7's validation error was still falling at its end: 16.9 -> 16.1 % > 3 % over
# its last 1,400 steps); docs/training.md. Data as phase 6 (configs/train_v4.yaml):
#   mvs-recon synth data/synth_v3 --scenes 32 --views 24 --seed 1       (17 finished scenes are used)
#   mvs-recon synth data/synth_v4 --scenes 40 --views 24 --seed 3       (14 finished scenes are used)
#   mvs-recon synth data/synth_v3_val --scenes 4 --views 24 --seed 1000
#   data/train_v4/ = links to the synthetic scenes + real_temple, real_sacre_coeur, real_sceaux
#   (mvs-recon pseudo-labels of plane-sweep workspaces; DTU scan24 is the evaluation set, not used)
base: train_v4.yaml
model:
  init: mvs_pipeline/weights/mvster_synth_v5.pt  # the next phase starts from v6
optim:
  lr: 0.0002
train:
  seed: 8
  steps: 2000
  out_dir: runs/v6
  time_limit_s: 4800      # stop with a checkpoint if the machine is slower than planned
