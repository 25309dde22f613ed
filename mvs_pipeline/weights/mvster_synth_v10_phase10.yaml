# Phase 10 (mvster_synth_v8): a fresh line of weights whose training data are only our own renders and
# CC BY photo sets, as the rule for shipped weights asks. Phases 5-9 (v3-v7) also trained on pseudo-labels
# of photo sets that are not CC BY (the Middlebury temple and dino, Sacre Coeur's Flickr photos, Sceaux
# castle), so this line starts again from v2, whose phases 1-4 saw synthetic scenes only; docs/training.md.
#   git show b420d77:mvs_pipeline/weights/mvster_synth_v2.pt > runs/init/mvster_synth_v2.pt
#   mvs-recon synth data/synth_v3 --scenes 17 --views 24 --seed 1
#   mvs-recon synth data/synth_v4 --scenes 14 --views 24 --seed 3
#   mvs-recon synth data/synth_v3_val --scenes 4 --views 24 --seed 1000
#   for NAME in skull_cameramoves_flash buddha_gray (CC BY 4.0, ../shared/datasets):
#     mvs-recon run ../shared/datasets/NAME/images WS --config fast --depth-method planesweep --until depth
#     mvs-recon pseudo-labels WS data/real_labels_cc/NAME --method planesweep
#   (labels from the classical plane sweep and refinement: no learned weights in them). The fast preset
#   registers the skull as two models of 8 photos (01-04 + 13-16 kept); its other half, photos 05-12 in
#   a folder of their own, registers 5 and is the scene real_skull_b.
#   data/train_v8/ = links to the 31 synthetic scenes + real_NAME -> data/real_labels_cc/NAME
#   (DTU scan24 is the evaluation set, not used)
base: train_v4.yaml
data:
  root: data/train_v8
  scenes: [
    v3_scene_00000, v3_scene_00001, v3_scene_00002, v3_scene_00003,
    v3_scene_00004, v3_scene_00005, v3_scene_00006, v3_scene_00007,
    v3_scene_00008, v3_scene_00009, v3_scene_00010, v3_scene_00011,
    v3_scene_00012, v3_scene_00013, v3_scene_00014, v3_scene_00015,
    v3_scene_00016, v4_scene_00000, v4_scene_00001, v4_scene_00002,
    v4_scene_00003, v4_scene_00004, v4_scene_00005, v4_scene_00006,
    v4_scene_00007, v4_scene_00008, v4_scene_00009, v4_scene_00010,
    v4_scene_00011, v4_scene_00012, v4_scene_00013,
    real_skull, real_skull_b, real_buddha, real_skull, real_skull_b, real_buddha,
    real_skull, real_skull_b, real_buddha, real_skull, real_skull_b, real_buddha,
  ]
val:
  scenes: []              # val starts from data: every scene of its own root
model:
  init: runs/init/mvster_synth_v2.pt  # synthetic-only phases 1-4; the next phase of this line starts from v8
optim:
  lr: 0.0005
train:
  seed: 10
  steps: 2600
  out_dir: runs/v8
  time_limit_s: 5400      # stop with a checkpoint if the machine is slower than planned
  threads: 2              # a quiet machine (nothing else heavy runs beside this phase)
