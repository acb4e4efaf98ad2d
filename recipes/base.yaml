# Shared settings of the CPU-sized recipes (pitch_sweep.yaml, smoke.yaml include this file).
# Every field is documented by `vrkit run --schema`. Units: degrees and metres.

seed: 0

data:
  adapter: procedural        # the built-in procedural world: renders any rig, so oracles are possible
  options:                   # ProceduralWorld's constructor arguments (see its docstring)
    seed: 0                  # the towns and traffic; data does not depend on the top-level seed
    # Many short scenes, not a few long ones: 10 Hz frames of one scene are near duplicates, and
    # LSS trained on 8 scenes of 40 frames memorised them (test IoU fell after 800 steps).
    # val: held-out drives in the training towns, for choices the test towns must not make
    # (the NVS fraction per target, step counts, learning rates); rendered only where asked for.
    scenes: {train: 40, val: 8, test: 12}
    towns: {train: 4, test: 2}
    frames_per_scene: 8      # at 10 Hz: 320 training and 96 test frames per rig
    lidar: false             # BEV training never reads lidar, so it is not rendered
  train_split: train         # training towns
  test_split: test           # other towns, never seen in training
  val_split: val             # training towns, other drives: picks the NVS fraction (paper_table1)

rigs:
  # The nuScenes CAM_FRONT calibration, full frame shrunk to 176x96 (divisible by LSS's stride 8).
  # The feasibility prototype reached vehicle IoU 0.33 at this size on a CPU.
  source: {preset: nuscenes_front, resize: [176, 96]}

grid:                        # front camera only: 50 m ahead, 25 m either side, 0.5 m cells (100x100)
  x: [0.0, 50.0]
  y: [-25.0, 25.0]
  resolution: 0.5
  classes: {vehicle: ["vehicle.*"]}
  # A third of the labelled vehicle cells belong to vehicles the camera cannot see at all (behind
  # the camera's field of view or fully hidden): they leave the loss and the IoU, as in CVT.
  min_visibility: 0.1

model:
  name: lss                  # Lift-Splat-Shoot; `cvt` is the other built-in model
  options: {}                # small CPU defaults (stride 8, depth 4..49 m in 1 m bins)

train:
  batch_size: 16
  lr: 1.0e-3
  weight_decay: 1.0e-7
  schedule: cosine
  loss: bce
  pos_weight: 2.0
  max_steps: 1000
  num_workers: 0
  image_size: null           # use the rig's image size
  augment: false
  flip: true                 # left-right mirrored samples: no viewpoint change, twice the scenes

# Passed unchanged to lightning.Trainer: `--set trainer.accelerator=gpu --set trainer.devices=8
# --set trainer.strategy=ddp` runs the same recipe on many GPUs.
trainer:
  accelerator: auto
  devices: 1
  # auto (vrkit's value): bf16-mixed where the device computes bfloat16 natively (AMX or AVX512-BF16
  # CPUs, Ampere+ GPUs), else 32-true. On this project's two-core CPU a pitch_sweep step takes
  # 0.08 s against 0.15 s, with the same IoUs within seed noise (docs/paper_reproduction.md).
  # View-synthesizer fits keep float32. --set trainer.precision=32-true for the float32 numbers.
  precision: auto

outputs:
  plots: true
  html: true
  examples: 4
