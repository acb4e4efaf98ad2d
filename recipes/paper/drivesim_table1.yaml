# The paper's Table 1 setting on its released DRIVE Sim data: a CVT model trained on real data
# and evaluated on the default front-camera viewpoint and on the six target viewpoints of
# Table 1, with the Source, Source* and extrinsic-augmentation baselines and an NVS column.
#
#   vrkit run recipes/paper/drivesim_table1.yaml --set data.options.root=/data/nuscenes \
#       --set data.options.version=v1.0-trainval --set data.test.options.root=/data/DRIVESim_datasets
#
# The paper trains on 30k real images of an internal rig; here the real training data is any
# nuScenes-format data set (data.options). DRIVE Sim (data.test; the release's DRIVESim_datasets
# folder with frames/ and sql_template/) is test only. The report's "Domain gap" section gives
# the source model on the training data's own validation split beside DRIVE Sim's source
# viewpoint. The shipped rgb_jpeg_rectified images are used, or the raw f-theta ones are
# rectified to 50 degrees on the fly (data.test.options.images: raw). Layout: docs/vrbench.md.
#
# Labels: the training data is labelled with CVT's vehicle definition (bev: cvt: no emergency
# vehicles, only boxes at least 40% visible), DRIVE Sim with vrkit's cell-centre rule;
# --set data.test.options.bev=released scores on the release's own label masks instead (rounded
# box vertices filled, about half a cell larger towards +x and +y; docs/vrbench.md, "Labels").
#
# A model trained elsewhere (a vrkit model.pt, a Lightning .ckpt of BEVTask, a state dict) is
# evaluated as it is, without any training data:
#   vrkit run recipes/paper/drivesim_table1.yaml --set data.test.options.root=/data/DRIVESim_datasets \
#       --set data.options.root=/data/nuscenes --set model.checkpoint=cvt.ckpt --set train.max_steps=0 \
#       --set 'experiments=[{kind: source}, {kind: source_star}]'
# (data.options.root is still named: Source* passes the training rig's calibration.)
#
# Targets are named after the viewpoint folders; deltas are vrkit's (pitch + looks up, metres).
# The release's table lists viewpoints 7 and 8 as "+5" and "+10" DriveWorks pitch, which looks
# DOWN (README: "-5 / -10 degrees, looking downwards"); the adapter refuses a target whose sign
# disagrees with the data. Every test set, and the synthesizer's target, takes the data's own
# calibration of its viewpoint.

name: drivesim_table1
seed: 0

data:
  adapter: nuscenes              # the real training data
  options:
    root: null                   # required: --set data.options.root=PATH
    version: v1.0-trainval
    cameras: [CAM_FRONT]
    bev: cvt                     # CVT's vehicle definition: what the source model trains on
    lidar: false
  train_split: train
  test_split: val
  test:
    adapter: vrbench
    options:
      root: null                 # required: --set data.test.options.root=PATH
      layout: drivesim
    split: test

rigs:
  # Names the source viewpoint (idx 0); frames carry the rectified 50-degree pinhole and the
  # session rig's pose.
  source: {preset: nuscenes_front, resize: [480, 224], name: camera_front_wide_120fov_0}
  targets:                       # Table 1's rows
    - {name: camera_front_wide_120fov_8, perturb: {pitch: -10}}
    - {name: camera_front_wide_120fov_7, perturb: {pitch: -5}}
    - {name: camera_front_wide_120fov_10, perturb: {pitch: 5}}
    - {name: camera_front_wide_120fov_2, perturb: {depth: 1.5}}
    - {name: camera_front_wide_120fov_3, perturb: {height: 0.2}}
    - {name: camera_front_wide_120fov_6, perturb: {height: 0.8}}
    # The release's other viewpoints: idx 4, 5 (height 0.4, 0.6), 9 (pitch -10, height 0.6), 11 (pitch +10).

grid:                            # the released labels' grid: 100 m x 100 m at 0.5 m
  x: [-50.0, 50.0]
  y: [-50.0, 50.0]
  resolution: 0.5
  classes: {vehicle: ["vehicle.*"]}

model:
  name: cvt                      # Table 1 reports CVT: the published network, with its training preset
  options: {variant: reference}  # (+ pretrained: PATH for its ImageNet EfficientNet-B4 trunk)

synthesizers:
  homography: {name: homography, options: {}}

train:
  batch_size: 8
  lr: 4.0e-3
  schedule: onecycle
  loss: focal
  max_steps: 3000
  image_size: [480, 224]         # the released loader's CVT input size (resized, no crop)

experiments:
  - {kind: source}               # Source: trained on idx 0, evaluated on every viewpoint
  - {kind: source_star}          # Source*: target images with the source calibration
  - {kind: extrinsic_aug}        # Extr Aug: random rotations within the targets' pitch range
  - {kind: nvs, synthesizer: homography, fractions: [0.25, 0.5, 1.0]}   # "Ours": best of 25/50/100 %

trainer:
  accelerator: auto
  devices: 1
  precision: 32-true

outputs:
  plots: true
  html: true
  examples: 2
