# The paper's Figure 3 on its released CARLA data: train a BEV model on the source rig (pitch0,
# nuScenes CAM_FRONT calibration, Town03) and evaluate it on every viewpoint's Town05 test set,
# beside an oracle per viewpoint trained on that viewpoint's own Town03 frames (36 models: pick
# some with --set 'experiments[1].targets=[pitch-8, pitch8]' on a small budget).
#
# Evaluate a model trained elsewhere instead (a vrkit model.pt or a Lightning .ckpt of BEVTask):
#   --set model.checkpoint=PATH --set train.max_steps=0 --set 'experiments=[{kind: source}]'

#
#   vrkit run recipes/paper/carla_sweeps.yaml --set data.options.root=/data/vrbench/carla
#   vrkit run recipes/paper/carla_sweeps.yaml --plan --set data.options.root=/data/vrbench/carla
#
# ROOT holds one folder per viewpoint as the release's tarballs unpack (pitch0/home/carla/town03/...)
# and nusccalib.json from NVlabs/viewpoint-robustness (or set data.options.calibration). The
# layout, sign conventions and units are in docs/vrbench.md.
#
# Targets are named after the viewpoint folders. Their deltas are in vrkit's convention and must
# agree with what the data's info.json says (the adapter refuses a mismatch with one line saying
# what the data has): pitch + looks up, yaw + turns LEFT (CARLA's yaw turns right, so folder yaw16
# is yaw -16 here), height in metres (folder names count inches: height15 = 0.381 m). Frames carry
# the data's exact calibration, so the rigs below only have to name the viewpoint and its change.
#
# Sizes: the paper trains LSS and CVT on 25k images for 30 epochs and tests on 5000 per rig. This
# recipe trains at 256x256 for 5000 steps and evaluates on 5000 frames; raise train.max_steps for
# the paper's budget (--set train.max_steps=190000 --set trainer.devices=4 ...).

name: carla_sweeps
seed: 0

data:
  adapter: vrbench
  options:
    root: null                   # required: --set data.options.root=PATH
    layout: carla
    max_frames: {test: 5000}     # the paper's 5000 test images per rig
    # The paper's numbers are scored on the released loaders' masks (rounded box vertices filled,
    # about half a cell larger towards +x and +y), which vrkit's cell-centre rule matches at IoU
    # 0.745 only: train and score on those (docs/vrbench.md, "Labels"). bev: vrkit for vrkit's own.
    bev: released
  train_split: train             # Town03
  test_split: test               # Town05

rigs:
  # The rig only names the source viewpoint; its frames come with the calibration of
  # nusccalib.json (a nuScenes CAM_FRONT, 512x512 images in the release).
  source: {preset: nuscenes_front, resize: [512, 512], name: pitch0}
  targets:                       # 10 pitch, 10 yaw, 10 height and 5 pitch+height viewpoints
    - {name: pitch-20, perturb: {pitch: -20}}
    - {name: pitch-16, perturb: {pitch: -16}}
    - {name: pitch-12, perturb: {pitch: -12}}
    - {name: pitch-8, perturb: {pitch: -8}}
    - {name: pitch-4, perturb: {pitch: -4}}
    - {name: pitch4, perturb: {pitch: 4}}
    - {name: pitch8, perturb: {pitch: 8}}
    - {name: pitch12, perturb: {pitch: 12}}
    - {name: pitch16, perturb: {pitch: 16}}
    - {name: pitch20, perturb: {pitch: 20}}
    - {name: yaw-20, perturb: {yaw: 20}}
    - {name: yaw-16, perturb: {yaw: 16}}
    - {name: yaw-12, perturb: {yaw: 12}}
    - {name: yaw-8, perturb: {yaw: 8}}
    - {name: yaw-4, perturb: {yaw: 4}}
    - {name: yaw4, perturb: {yaw: -4}}
    - {name: yaw8, perturb: {yaw: -8}}
    - {name: yaw12, perturb: {yaw: -12}}
    - {name: yaw16, perturb: {yaw: -16}}
    - {name: yaw20, perturb: {yaw: -20}}
    - {name: height3, perturb: {height: 0.0762}}
    - {name: height6, perturb: {height: 0.1524}}
    - {name: height9, perturb: {height: 0.2286}}
    - {name: height12, perturb: {height: 0.3048}}
    - {name: height15, perturb: {height: 0.381}}
    - {name: height18, perturb: {height: 0.4572}}
    - {name: height21, perturb: {height: 0.5334}}
    - {name: height24, perturb: {height: 0.6096}}
    - {name: height27, perturb: {height: 0.6858}}
    - {name: height30, perturb: {height: 0.762}}
    - {name: pitch_height-4_6, perturb: {pitch: -4, height: 0.1524}}
    - {name: pitch_height-8_12, perturb: {pitch: -8, height: 0.3048}}
    - {name: pitch_height-12_18, perturb: {pitch: -12, height: 0.4572}}
    - {name: pitch_height-16_24, perturb: {pitch: -16, height: 0.6096}}
    - {name: pitch_height-20_30, perturb: {pitch: -20, height: 0.762}}

grid:                            # the released labels' grid: 100 m x 100 m around the ego at 0.5 m
  x: [-50.0, 50.0]
  y: [-50.0, 50.0]
  resolution: 0.5
  classes: {vehicle: ["vehicle.*"]}

model:
  name: lss                      # the paper's Figure 3 shows LSS and CVT: --set model.name=cvt
  options: {}

train:
  batch_size: 8
  lr: 1.0e-3
  max_steps: 5000
  image_size: [256, 256]         # the release's 512x512 halved (divisible by LSS's and CVT's strides)
  augment: true                  # training only: vrkit never augments evaluation data

experiments:
  - {kind: source}               # Figure 3's "source": trained on pitch0, tested on every viewpoint
  - {kind: oracle}               # Figure 3's "oracle": trained on each viewpoint's own Town03 frames

trainer:
  accelerator: auto
  devices: 1
  precision: 32-true

outputs:
  plots: true
  html: true
  examples: 2
