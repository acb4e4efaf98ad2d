# GPU-scale settings shared by the recipes in this folder: the paper's sizes, not a laptop's.
#
# The paper (Section 3): 25,000 training images from the front camera of the nuScenes rig, 5,000
# test images per target rig from another town, LSS and CVT at nuScenes resolution, 30 epochs.
# Here: 50 training scenes of 500 frames (25,000 frames) and 10 test scenes (5,000), images
# 352x128 (LSS's input size), the LSS paper's model options, and a multi-GPU trainer block.
# Run on one node with 8 GPUs:   vrkit run recipes/paper/pitch_sweep.yaml
# or one stage per cluster job:  vrkit run recipes/paper/pitch_sweep.yaml --only 'train/oracle/pitch-8'

include: ../base.yaml

data:
  options:
    scenes: {train: 50, val: 5, test: 10}   # val: held-out drives of the training towns
    frames_per_scene: 500
    blocks: 4
    image_size: [352, 128]
    lidar: false

rigs:
  source: {preset: nuscenes_front, resize: [352, 128]}

grid:
  x: [0.0, 50.0]
  y: [-25.0, 25.0]
  resolution: 0.5

model:
  name: lss
  options: {backbone: efficientnet, backbone_size: b0, stride: 16, depth: [4.0, 45.0, 1.0], channels: 64, bev_channels: 64}

train:
  batch_size: 256              # the global batch: 32 per GPU on 8 GPUs (each DDP process loads batch_size / devices)
  lr: 1.0e-3
  max_steps: 25000             # about 30 epochs of 25,000 frames at 8 x 32 per step
  num_workers: 8

trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp
  precision: 16-mixed
