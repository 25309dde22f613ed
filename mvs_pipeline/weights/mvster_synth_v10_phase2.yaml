# phase 2 of the shipped run: continue from phase 1's weights at a restarted learning rate (the model is far from converged)
base: /work/train_runs/synth_v1.yaml
model:
  init: /work/train_runs/synth_v1/model.pt
optim:
  lr: 0.001
  warmup_steps: 0
  milestones: [0.6, 0.85]
train:
  steps: 560
  seed: 1
  out_dir: /work/train_runs/synth_v1_ft
  time_limit_s: 1200
  val_every: 150
