# Train on nuScenes-format data, evaluate in the built-in world across pitch changes: the paper's
# setting (train on real data, test in simulation, where any rig can be rendered).
#
#   vrkit run recipes/nuscenes_pitch_sweep.yaml --set data.options.root=/data/nuscenes
#   vrkit run recipes/nuscenes_pitch_sweep.yaml --set data.options.root=/data/nuscenes \
#       --set data.options.version=v1.0-trainval
#
# Any nuScenes-format folder works, e.g. one exported from vrkit itself (another town than the
# test towns, so the domain gap is small but not zero):
#   vrkit export nuscenes "procedural:seed=7,scenes={train: 8, val: 2}" --out exports/nusc_town
#   vrkit run recipes/nuscenes_pitch_sweep.yaml --set data.options.root=exports/nusc_town \
#       --set data.options.version=v1.0-vrkit
#
# The report's "Domain gap" section gives the source model's IoU on the training data's own
# validation split beside its IoU in the built-in world at the source rig; every simulated
# number includes that gap. Oracles train on the built-in world's renders of each target rig.
# CPU-sized like pitch_sweep.yaml; paper scale: raise train.max_steps and use GPUs.

name: nuscenes_pitch_sweep
seed: 0

data:
  adapter: nuscenes
  options:
    root: null                   # required: --set data.options.root=PATH
    version: v1.0-mini
    cameras: [CAM_FRONT]         # the paper's source rig
    bev: lss                     # LSS's vehicle definition (every vehicle.*)
    lidar: false                 # BEV training never reads lidar
    image_size: [176, 96]        # the same size as the test world's images
  train_split: train
  test_split: val                # nuScenes' test split has no labels
  test:                          # evaluation data: the built-in world renders every target rig
    adapter: procedural
    options:
      seed: 0
      scenes: {train: 8, test: 4}
      frames_per_scene: 40
      lidar: false
    split: test
    train_split: train           # what the oracles train on

rigs:
  # Nominal nuScenes CAM_FRONT at 176x96; nuScenes frames keep their own per-scene calibration,
  # the built-in world renders exactly this rig and its perturbations.
  source: {preset: nuscenes_front, resize: [176, 96]}
  sweeps:
    - {pitch: [-8, -4, -2, -1, 1, 2, 4, 8]}

grid:                            # front camera only: 50 m ahead, 25 m either side, 0.5 m cells
  x: [0.0, 50.0]
  y: [-25.0, 25.0]
  resolution: 0.5
  classes: {vehicle: ["vehicle.*"]}

model:
  name: lss
  options: {bev_channels: 8}

train:
  batch_size: 8
  max_steps: 800
  lr: 3.0e-3
  schedule: onecycle
  pos_weight: 2.0

synthesizers:
  homography: {name: homography, options: {}}

experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle, targets: [pitch-4, pitch+4]}

trainer:
  accelerator: auto
  devices: 1
  precision: auto              # as recipes/base.yaml: bf16-mixed where the device has native bfloat16

outputs:
  plots: true
  html: true
  examples: 4
