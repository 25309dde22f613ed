# Phase 12 (mvster_synth_v10): v9 trained further on the same kind of data (our own renders and the CC BY
# photo sets only, the rule for shipped weights), with 10 more synthetic scenes (sets 7 and 9); the
# pseudo-labels are phase 11's (v8's default depth stage); docs/training.md "Phase 12".
#   git show d4aa7d1:mvs_pipeline/weights/mvster_synth_v9.pt > runs/init/mvster_synth_v9.pt
#   mvs-recon synth data/synth_v3 --scenes 17 --views 24 --seed 1
#   mvs-recon synth data/synth_v4 --scenes 14 --views 24 --seed 3
#   mvs-recon synth data/synth_v5 --scenes 10 --views 24 --seed 5
#   mvs-recon synth data/synth_v6 --scenes 5 --views 24 --seed 7
#   mvs-recon synth data/synth_v7 --scenes 5 --views 24 --seed 9
#   mvs-recon synth data/synth_v3_val --scenes 4 --views 24 --seed 1000
#   data/real_labels_v9/NAME: as in train_v9.yaml (skull, skull_b, buddha; v8's default depth stage)
#   data/train_v10/ = links to the 51 synthetic scenes + real_NAME -> data/real_labels_v9/NAME
#   (DTU scan24 is the evaluation set, not used)
base: train_v9.yaml
data:
  root: data/train_v10
  scenes: [
    v3_scene_00000, v3_scene_00001, v3_scene_00002, v3_scene_00003,
    v3_scene_00004, v3_scene_00005, v3_scene_00006, v3_scene_00007,
    v3_scene_00008, v3_scene_00009, v3_scene_00010, v3_scene_00011,
    v3_scene_00012, v3_scene_00013, v3_scene_00014, v3_scene_00015,
    v3_scene_00016, v4_scene_00000, v4_scene_00001, v4_scene_00002,
    v4_scene_00003, v4_scene_00004, v4_scene_00005, v4_scene_00006,
    v4_scene_00007, v4_scene_00008, v4_scene_00009, v4_scene_00010,
    v4_scene_00011, v4_scene_00012, v4_scene_00013, v5_scene_00000,
    v5_scene_00001, v5_scene_00002, v5_scene_00003, v5_scene_00004,
    v5_scene_00005, v5_scene_00006, v5_scene_00007, v5_scene_00008,
    v5_scene_00009, v6_scene_00000, v6_scene_00001, v6_scene_00002,
    v6_scene_00003, v6_scene_00004, v7_scene_00000, v7_scene_00001,
    v7_scene_00002, v7_scene_00003, v7_scene_00004,
    real_skull, real_skull_b, real_buddha, real_skull, real_skull_b, real_buddha,
    real_skull, real_skull_b, real_buddha, real_skull, real_skull_b, real_buddha,
  ]
model:
  init: runs/init/mvster_synth_v9.pt  # phase 11 (ran as mvs_pipeline/weights/mvster_synth_v9.pt, in the package then);
                                       # the next phase of this line starts from v10
optim:
  lr: 0.0003
train:
  seed: 12
  steps: 4200
  out_dir: runs/v10
  time_limit_s: 7400      # stop with a checkpoint if the machine is slower than planned
  val_every: 1050
  threads: 2              # a quiet machine (nothing else heavy runs beside this phase)
