# Phase 11 (mvster_synth_v9): v8 trained further on the same kind of data (our own renders and the CC BY
# photo sets only, the rule for shipped weights), with 10 more synthetic scenes and pseudo-labels made again
# by today's default depth stage (MVSTER v8 + photometric refinement: v8's line is within the rule, so
# its depth may label photos); docs/training.md "Phase 11".
#   git show 1901851:mvs_pipeline/weights/mvster_synth_v8.pt > runs/init/mvster_synth_v8.pt
#   mvs-recon synth data/synth_v3 --scenes 17 --views 24 --seed 1
#   mvs-recon synth data/synth_v4 --scenes 14 --views 24 --seed 3
#   mvs-recon synth data/synth_v5 --scenes 10 --views 24 --seed 5
#   mvs-recon synth data/synth_v3_val --scenes 4 --views 24 --seed 1000
#   for NAME in skull_cameramoves_flash buddha_gray (CC BY 4.0, ../shared/datasets), and the skull's
#   photos 05-12 in a folder of their own (the fast preset's SfM splits the 17 photos):
#     mvs-recon run PHOTOS WS --config fast --until depth
#     mvs-recon pseudo-labels WS data/real_labels_v9/NAME --method mvster
#   data/train_v9/ = links to the 41 synthetic scenes + real_NAME -> data/real_labels_v9/NAME
#   (DTU scan24 is the evaluation set, not used)
base: train_v8.yaml
data:
  root: data/train_v9
  scenes: [
    v3_scene_00000, v3_scene_00001, v3_scene_00002, v3_scene_00003,
    v3_scene_00004, v3_scene_00005, v3_scene_00006, v3_scene_00007,
    v3_scene_00008, v3_scene_00009, v3_scene_00010, v3_scene_00011,
    v3_scene_00012, v3_scene_00013, v3_scene_00014, v3_scene_00015,
    v3_scene_00016, v4_scene_00000, v4_scene_00001, v4_scene_00002,
    v4_scene_00003, v4_scene_00004, v4_scene_00005, v4_scene_00006,
    v4_scene_00007, v4_scene_00008, v4_scene_00009, v4_scene_00010,
    v4_scene_00011, v4_scene_00012, v4_scene_00013,
    v5_scene_00000, v5_scene_00001, v5_scene_00002, v5_scene_00003,
    v5_scene_00004, v5_scene_00005, v5_scene_00006, v5_scene_00007,
    v5_scene_00008, v5_scene_00009,
    real_skull, real_skull_b, real_buddha, real_skull, real_skull_b, real_buddha,
    real_skull, real_skull_b, real_buddha, real_skull, real_skull_b, real_buddha,
  ]
model:
  init: runs/init/mvster_synth_v8.pt  # phase 10 (ran as mvs_pipeline/weights/mvster_synth_v8.pt, in the package then);
                                       # the next phase of this line starts from v9
optim:
  lr: 0.0003
train:
  seed: 11
  steps: 3400
  out_dir: runs/v9
  time_limit_s: 6900      # stop with a checkpoint if the machine is slower than planned
  val_every: 850
  threads: 2              # a quiet machine (nothing else heavy runs beside this phase)
