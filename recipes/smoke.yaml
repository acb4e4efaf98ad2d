# Tiny end-to-end run for CI: two targets, a few steps. It checks that every stage runs, not accuracy.
#
#   vrkit run recipes/smoke.yaml

include: base.yaml
name: smoke

data:
  options:
    scenes: {train: 1, val: 1, test: 1}
    frames_per_scene: 8
    blocks: 1
    lidar: false

rigs:
  targets:
    - {perturb: {pitch: -4}}   # named pitch-4
    - {perturb: {pitch: 4}}    # named pitch+4

train:
  batch_size: 4
  max_steps: 20

experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: oracle}

outputs:
  plots: true
  html: true
  examples: 1
