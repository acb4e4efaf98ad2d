# Evaluate an LSS model trained with the official code on new rigs, then fine-tune it on re-rendered
# nuScenes data. GPU-scale: the published network at its published input size, six cameras.
#
#   evaluate only (the checkpoint as it is, on the source rig and every target):
#     vrkit run recipes/paper/official_checkpoint.yaml --set data.options.root=/data/nuscenes \
#         --set model.checkpoint=model525000.pt --set train.max_steps=0
#   evaluate, and fine-tune one model per target on half the frames re-rendered into it:
#     vrkit run recipes/paper/official_checkpoint.yaml --set data.options.root=/data/nuscenes \
#         --set model.checkpoint=model525000.pt
#
# model525000.pt is the plain state dict nv-tlabs/lift-splat-shoot saves (and releases); it loads
# strictly into `lss` with `variant: reference`, the published network. For a CVT checkpoint (a
# Lightning .ckpt of bradyz/cross_view_transformers) use CVT's view of the images (480x270, top
# 46 rows cut) and its label definition:
#     --set model.name=cvt --set model.checkpoint=cvt_nuscenes_vehicles_50k.ckpt \
#     --set 'data.options.image_size=[480, 270]' --set 'data.options.crop=[0, 46, 480, 224]' \
#     --set 'rigs.source.resize=[480, 270]' --set 'rigs.source.crop=[0, 46, 480, 224]' --set data.options.bev=cvt
# The variant's training preset supplies the published optimisation for every train field this file
# leaves unset (LSS: Adam 1e-3, weight decay 1e-7, gradient clip 5, pos_weight 2.13; CVT: AdamW 4e-3
# one-cycle, clip 5, focal loss, visibility >= 40%); `vrkit run ... --plan` shows the result.
#
# Images are seen as the official LSS loader shows them at test time: resized to 352x198, rows
# 48..175 kept (128 rows), the principal point moved with the crop; the built-in world renders the
# same cropped cameras. The report's "Domain gap" line gives the source-rig IoU on nuScenes itself
# (the published checkpoint: 33 vehicle IoU) beside the built-in world's.

name: official_checkpoint
seed: 0

data:
  adapter: nuscenes
  options:
    root: null                   # required: --set data.options.root=PATH
    version: v1.0-trainval
    cameras: [CAM_FRONT_LEFT, CAM_FRONT, CAM_FRONT_RIGHT, CAM_BACK_LEFT, CAM_BACK, CAM_BACK_RIGHT]   # LSS's order
    bev: lss                     # LSS's vehicle definition (every vehicle.*)
    lidar: false
    image_size: [352, 198]       # LSS's test-time resize of 1600x900 (x0.22) ...
    crop: [0, 48, 352, 128]      # ... and crop to its final_dim, 128x352
  train_split: train
  test_split: val
  test:                          # evaluation data: the built-in world renders every target rig
    adapter: procedural
    options:
      seed: 0
      scenes: {train: 8, test: 10}
      frames_per_scene: 100
      lidar: false
    split: test
    train_split: train

rigs:
  source: {preset: nuscenes_6cam, resize: [352, 198], crop: [0, 48, 352, 128]}
  sweeps:
    - {pitch: [-10, -5, 5, 10]}
    - {height: [0.2, 0.4, 0.8]}

grid: {}                         # the papers' grid: 100 m x 100 m around the ego vehicle, 0.5 m cells

model:
  name: lss
  options: {variant: reference}
  checkpoint: null               # required: --set model.checkpoint=PATH (a model525000.pt, or a CVT .ckpt)

train:
  batch_size: 4                  # the global batch: 4 per GPU on one GPU, as the official code (x devices for more)
  max_steps: 5000                # fine-tuning steps; 0 evaluates the checkpoint only
  num_workers: 8

synthesizers:
  homography: {name: homography, options: {}}

experiments:
  - {kind: source, train: {max_steps: 0}}   # the checkpoint as it is, on every rig
  - {kind: nvs, synthesizer: homography, fractions: [0.5]}

trainer:
  accelerator: gpu
  devices: 1
  precision: 32-true

outputs:
  plots: true
  html: true
  examples: 4
