# Preview a rig before it exists: predict the source model's IoU on each target rig from the
# source rig's test split re-rendered there (labels unchanged), and check the prediction against
# the truth, which the built-in world can render. No download.
#
#   vrkit run recipes/preview.yaml --parallel 2 # outputs in runs/preview; 4 to 5 min on two cores
#   vrkit run recipes/preview.yaml              # one stage at a time: 4.5 to 5.5 min
#   vrkit run recipes/preview.yaml --plan       # the stages
#
# Targets: pitch_sweep.yaml's eight pitch changes, two heights and a depth (recipes/paper_table1.yaml's).
# The homography synthesizer is exact for rotations and previews every target; the Worldsheet
# synthesizer (fitted once on the source training frames) previews the translations, where a
# homography can only assume a flat world. The report's "Preview" section gives, per target,
# the predicted IoU on all cells and on the cells the synthesized views cover, beside the
# measured IoU, the error, Kendall's tau over the targets and plots against each rig delta.
# The model sees the synthesized views' holes filled from their nearest shown pixel (an
# experiment's `holes: black` shows them as synthesized). The source model is pitch_sweep.yaml's
# (same data, model and training). docs/preview.md has the measured tables and their commands;
# recipes/preview_study.yaml is this recipe over three seeds and more targets.

include: base.yaml
name: preview

data:
  options:
    lidar: [train]           # the Worldsheet fit's depth supervision; the test splits need none

rigs:
  sweeps:
    - {pitch: [-8, -4, -2, -1, 1, 2, 4, 8]}
  targets:
    - {perturb: {height: 0.2}}   # height+0.20
    - {perturb: {height: 0.8}}   # height+0.80
    - {perturb: {depth: 1.5}}    # depth+1.50

model:
  name: lss
  options: {bev_channels: 8}     # as pitch_sweep.yaml

train:                           # as pitch_sweep.yaml
  batch_size: 8
  max_steps: 700
  lr: 3.0e-3
  schedule: onecycle

synthesizers:
  homography: {name: homography, options: {}}
  worldsheet: {name: worldsheet, options: {max_steps: 500}}   # half of paper_table1's fit: 5 minutes in all (docs/preview.md)

experiments:
  - {kind: source}               # evaluated on every target's own renders: the measured IoU
  - {kind: preview, synthesizer: homography}
  - {kind: preview, synthesizer: worldsheet, targets: [height+0.20, height+0.80, depth+1.50]}
