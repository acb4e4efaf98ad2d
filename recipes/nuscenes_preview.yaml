# Preview candidate rigs for a nuScenes-format data set and your own checkpoint, with no
# target-rig data: the checkpoint is evaluated on the data's validation split re-rendered into
# each candidate rig (labels unchanged), and on the recorded rig itself.
#
#   vrkit run recipes/nuscenes_preview.yaml --set data.options.root=DIR --set model.checkpoint=FILE
#
# DIR is any nuScenes-format folder (v1.0-mini by default; --set data.options.version=...), FILE
# a vrkit model.pt, a Lightning .ckpt of a BEVTask or a plain state dict of the model below. The
# plan has no prepare stage for any target rig. The report's "Preview" section gives the predicted
# IoU per candidate rig (all cells and covered cells) and the predicted change from the
# recorded rig. Edit rigs.sweeps / rigs.targets for your candidates; add a synthesizer (say
# worldsheet, which needs lidar and fits on the training split) for translations.
# Trying it on the built-in world: README.md, "Preview a rig".

name: nuscenes_preview
seed: 0

data:
  adapter: nuscenes
  options:
    root: null                   # required: --set data.options.root=PATH
    version: v1.0-mini
    cameras: [CAM_FRONT]
    bev: lss
    lidar: false
    image_size: [176, 96]
  train_split: train
  test_split: val                # nuScenes' test split has no labels

rigs:
  source: {preset: nuscenes_front, resize: [176, 96]}
  sweeps:
    - {pitch: [-8, -4, -2, 2, 4, 8]}
  targets:
    - {perturb: {height: 0.2}}
    - {perturb: {height: 0.8}}

grid:
  x: [0.0, 50.0]
  y: [-25.0, 25.0]
  resolution: 0.5
  classes: {vehicle: ["vehicle.*"]}

model:
  name: lss
  options: {bev_channels: 8}
  checkpoint: null               # required: --set model.checkpoint=FILE

train:
  max_steps: 0                   # evaluate the checkpoint as it is
  batch_size: 8

synthesizers:
  homography: {name: homography, options: {}}

experiments:
  - {kind: preview, synthesizer: homography}

trainer:
  accelerator: auto
  devices: 1
  precision: auto

outputs:
  plots: true
  html: true
  examples: 2
