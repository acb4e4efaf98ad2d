# Figure 3 of the paper, last panel: pitch down and height up together (paired sweep: the i-th
# pitch goes with the i-th height), as a camera mounted higher and tilted towards the road.
#
#   vrkit run recipes/pitch_height_sweep.yaml   # outputs in runs/pitch_height_sweep
#
# CPU-sized like pitch_sweep.yaml. The paper goes from 0 deg / 0 in to -20 deg / 30 in in steps of
# -4 deg and 6 in (recipes/paper/pitch_height_sweep.yaml); here smaller steps near zero.

include: pitch_sweep.yaml
name: pitch_height_sweep

rigs:
  sweeps:
    - {pitch: [-1, -2, -4, -8], height: [0.05, 0.1, 0.2, 0.4]}   # degrees and metres, paired

experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}                  # pitch part only: the augmentation cannot move cameras
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle, targets: [pitch-2_height+0.10, pitch-8_height+0.40]}
