# Figure 3 of the paper, yaw panel: how much does a BEV model lose when the camera turns left or right?
#
#   vrkit run recipes/yaw_sweep.yaml            # outputs in runs/yaw_sweep
#
# CPU-sized like pitch_sweep.yaml (base.yaml: one front camera at 176x96, the procedural world):
# a source model, source* and extrinsic augmentation for every target, oracles on four targets.
# Expect roughly pitch_sweep's time plus two oracles (about 25 minutes on two free cores). The
# paper sweeps -20..20 deg every 4 deg (recipes/paper/yaw_sweep.yaml); here the steps are finer
# near zero because small changes already cost accuracy (shared/notes/feasibility.md).

include: pitch_sweep.yaml
name: yaw_sweep

rigs:
  sweeps:
    - {yaw: [-8, -4, -2, -1, 1, 2, 4, 8]}   # targets yaw-8 ... yaw+8 (+ turns left)

experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}                  # random yaw within the targets' range
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}   # yaw is a pure rotation: exact
  - {kind: oracle, targets: [yaw-8, yaw-2, yaw+2, yaw+8]}
