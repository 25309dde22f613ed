# Phase 9 (mvster_synth_v7): v6 fine-tuned on the same synthetic scenes plus four real scenes relabelled
# with today's default depth method (the plane sweep with the eight-direction refinement) and the
# Middlebury dino from its calibrated cameras, each real scene listed four times (oversampled: they are
# ~5 % of the samples otherwise); docs/training.md. Data:
#   synthetic scenes as phase 6 (configs/train_v4.yaml): data/synth_v3 (17 scenes), data/synth_v4 (14)
#   mvs-recon run PHOTOS WS --config fast --depth-method planesweep --until depth   (temple, Sacre Coeur,
#     Sceaux: SfM; the dino: python scripts/middlebury_to_mvsnet.py, its calibrated cameras)
#   mvs-recon pseudo-labels WS data/real_labels2/NAME --method planesweep
#   data/train_v5/ = links to the 31 synthetic scenes + real_NAME -> data/real_labels2/NAME
#   (DTU scan24 is the evaluation set, not used)
base: train_v4.yaml
data:
  root: data/train_v5
  scenes: [
    v3_scene_00000, v3_scene_00001, v3_scene_00002, v3_scene_00003,
    v3_scene_00004, v3_scene_00005, v3_scene_00006, v3_scene_00007,
    v3_scene_00008, v3_scene_00009, v3_scene_00010, v3_scene_00011,
    v3_scene_00012, v3_scene_00013, v3_scene_00014, v3_scene_00015,
    v3_scene_00016, v4_scene_00000, v4_scene_00001, v4_scene_00002,
    v4_scene_00003, v4_scene_00004, v4_scene_00005, v4_scene_00006,
    v4_scene_00007, v4_scene_00008, v4_scene_00009, v4_scene_00010,
    v4_scene_00011, v4_scene_00012, v4_scene_00013,
    real_dino, real_sacre_coeur, real_sceaux, real_temple,
    real_dino, real_sacre_coeur, real_sceaux, real_temple,
    real_dino, real_sacre_coeur, real_sceaux, real_temple,
    real_dino, real_sacre_coeur, real_sceaux, real_temple,
  ]
val:
  scenes: []              # val starts from data: every scene of its own root
model:
  init: mvs_pipeline/weights/mvster_synth_v6.pt  # the next phase starts from v7
optim:
  lr: 0.0002
train:
  seed: 9
  steps: 2000
  out_dir: runs/v7
  time_limit_s: 4500      # stop with a checkpoint if the machine is slower than planned
