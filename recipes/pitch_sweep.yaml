# The main job: how robust is a BEV model to camera pitch changes, and what do the baselines give back?
#
#   vrkit run recipes/pitch_sweep.yaml            # run (outputs in runs/pitch_sweep)
#   vrkit run recipes/pitch_sweep.yaml --plan     # show the stages only
#
# CPU-sized (base.yaml): one front camera at 176x96, 320 training and 160 test frames per rig, LSS
# with 1000 steps of 16 frames for each source-rig model and 600 for each of the 8 oracles. At the
# feasibility prototype's ~80 training samples/s on two cores that is about 23 minutes of training
# for the 10 models; the runner's measurements decide the final sizes. Scale up with --set, e.g.
# --set train.max_steps=5000, or on GPUs with --set trainer.accelerator=gpu --set trainer.devices=4.

include: base.yaml
name: pitch_sweep

rigs:
  # Fine steps near zero: a degree or two already costs accuracy (shared/notes/feasibility.md), so
  # the shape of the drop shows only with 1 and 2 degree points. Targets are named pitch-8 ... pitch+8.
  sweeps:
    - {pitch: [-8, -4, -2, -1, 1, 2, 4, 8]}

experiments:
  - {kind: source}           # trained on the source rig, evaluated on it and on every target
  - {kind: source_star}      # the same model, given the source calibration with the target images
  - {kind: extrinsic_aug}    # random rotations of extrinsics and boxes within the targets' range (+-8 deg pitch)
  - kind: oracle             # trained on each target rig's own renders: the upper bound
    train: {max_steps: 600}
  # Novel view synthesis with the `homography` synthesizer (plugins/vrkit_homography): one model
  # per target and fraction, so it is left out of the CPU budget until the runner has measured it.
  # Enable it by uncommenting this line and the `synthesizers` block below:
  # - {kind: nvs, synthesizer: homography, fractions: [0.5], targets: [pitch-8, pitch-2, pitch+2, pitch+8]}

# synthesizers:
#   homography: {name: homography, options: {}}
