# The stage-1/2 curriculum that made mvster_synth_v2, phases 1-4 of v3 (docs/training.md, "Two training aids"):
# only stages 1-2 train (about 4x cheaper steps), stage 2 on guided ranges for half the samples.
# Follow it with train_synthetic (all four stages, guided_ranges 0.5) when there is time.
base: train_synthetic.yaml
model:
  guided_ranges: 0.5
  train_stages: 2
train:
  steps: 3500
  batch_size: 8
  out_dir: runs/synth_stage12
  val_every: 700
