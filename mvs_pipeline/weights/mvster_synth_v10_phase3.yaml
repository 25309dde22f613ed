# v2 of the shipped weights: continue from v1 (stage 1 partly learned) with guided ranges for stages 2-4
base: /work/main/configs/train_synthetic.yaml
data:
  root: /work/train_data/synth_train
val:
  root: /work/train_data/synth_val
model:
  init: /work/main/mvs_pipeline/weights/mvster_synth_v1.pt
  guided_ranges: 0.5
optim:
  lr: 0.001
  warmup_steps: 30
  milestones: [0.6, 0.8, 0.9]
train:
  steps: 2400
  seed: 2
  out_dir: /work/train_runs/synth_v2
  checkpoint_every: 50
  val_every: 400
  val_samples: 12
  threads: 1
