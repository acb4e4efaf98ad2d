# The main job: how robust is a BEV model to camera pitch changes, and what do the baselines give back?
#
#   vrkit run recipes/pitch_sweep.yaml            # run (outputs in runs/pitch_sweep)
#   vrkit run recipes/pitch_sweep.yaml --plan     # show the stages only
#
# CPU-sized for a two-core machine (base.yaml: one front camera at 176x96, 320 training frames
# from 40 scenes and 96 test frames per rig from other towns). Five models of 700 steps of 8
# frames each: the source model, extrinsic augmentation, one multi-rig NVS model (homography) and
# oracles on two targets. In bf16-mixed (base.yaml's precision: auto, on a CPU with native
# bfloat16) LSS takes about 0.09 s per step here (extrinsic augmentation 0.14 s: it re-rasterises
# rotated boxes and plans the pooling of every new calibration), five trainings about 6 minutes,
# and rendering under a minute in two processes: about 8 minutes in all (float32: about 11). The
# oracles of the other targets are one --set away:
#   --set 'experiments[4].targets=all'
# Paper scale on GPUs: recipes/paper/pitch_sweep.yaml, or here e.g. --set train.max_steps=5000
# --set trainer.accelerator=gpu --set trainer.devices=4.

include: base.yaml
name: pitch_sweep

rigs:
  # Fine steps near zero: a degree or two already costs accuracy (shared/notes/feasibility.md), so
  # the shape of the drop shows only with 1 and 2 degree points. Targets are named pitch-8 ... pitch+8.
  sweeps:
    - {pitch: [-8, -4, -2, -1, 1, 2, 4, 8]}

model:
  name: lss
  options: {bev_channels: 8}   # half the default BEV encoder width: cheaper per step on a CPU

train:
  batch_size: 8
  max_steps: 700
  # Chosen on the validation split (held-out drives of the training towns), never on test data:
  # benchmarks/choose_on_val.py, source model, seed 0, one-cycle. Validation IoU at 700 steps:
  # lr 1e-3 0.123, 3e-3 0.274, 1e-2 0.133; at lr 3e-3: 350 steps 0.000, 700 0.274, 1000 0.220.
  lr: 3.0e-3
  schedule: onecycle

synthesizers:
  homography: {name: homography, options: {}}   # plugins/vrkit_homography: exact for rotations

experiments:
  - {kind: source}           # trained on the source rig, evaluated on it and on every target
  - {kind: source_star}      # the same model, given the source calibration with the target images
  - {kind: extrinsic_aug}    # random rotations of extrinsics and boxes within the targets' range (+-8 deg pitch)
  # Half of the source training frames warped to targets drawn across the sweep; one model for all.
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle, targets: [pitch-4, pitch+4]}   # trained on those rigs' own renders: the upper bound
