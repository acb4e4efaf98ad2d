# Table 1 of the paper: six target rigs, every experiment.
#
#   vrkit run recipes/paper_table1.yaml         # outputs in runs/paper_table1
#
# Targets: pitch -10, -5, +5 deg; depth +1.5 m; height +0.2 m and +0.8 m. Experiments: the source
# model, source* (source calibration passed with the target images), extrinsic augmentation, novel
# view synthesis with the homography synthesizer (one model per target, half the source frames
# transformed; the paper used 25%, 50% and 100%: recipes/paper/paper_table1.yaml), the multi-rig
# variant (one model for all six targets) and an oracle per target.
#
# The paper's method: nvs_worldsheet re-renders half the source frames into each target with the
# Worldsheet synthesizer (fitted once on the source training sequences, with lidar supervision,
# SSIM, per-pixel minimum and automasking), one model per target, beside the homography baseline.
#
# CPU-sized (base.yaml plus pitch_sweep's model and steps): 21 models and one Worldsheet fit, about
# 50 minutes on two free cores (results: docs/paper_reproduction.md). Cut it down with --set, e.g.
# --set 'experiments[3].targets=[pitch-5]'.

include: pitch_sweep.yaml
name: paper_table1

data:
  options:
    lidar: true                  # the Worldsheet synthesizer's depth supervision (Eq. 2)

synthesizers:
  worldsheet: {name: worldsheet, options: {max_steps: 1000}}

rigs:
  sweeps: []
  targets:
    - {perturb: {pitch: -10}}    # pitch-10
    - {perturb: {pitch: -5}}     # pitch-5
    - {perturb: {pitch: 5}}      # pitch+5
    - {perturb: {depth: 1.5}}    # depth+1.50
    - {perturb: {height: 0.2}}   # height+0.20
    - {perturb: {height: 0.8}}   # height+0.80

experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}
  - {kind: nvs, synthesizer: homography, fractions: [0.5]}
  - {kind: nvs, synthesizer: worldsheet, fractions: [0.5]}          # the paper's "Ours"
  - {kind: nvs, name: nvs_multi, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
