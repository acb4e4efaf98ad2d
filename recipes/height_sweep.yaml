# Figure 3 of the paper, height panel: the camera moves up (or down) by a few decimetres.
#
#   vrkit run recipes/height_sweep.yaml         # outputs in runs/height_sweep
#
# CPU-sized like pitch_sweep.yaml. Height changes are translations: the homography synthesizer is
# exact on the road surface only (ground-plane homography) and a baseline elsewhere. Extrinsic
# augmentation only rotates, so it is left out here. The paper sweeps 0..30 in (0..0.76 m) every
# 3 in (recipes/paper/height_sweep.yaml).

include: pitch_sweep.yaml
name: height_sweep

rigs:
  sweeps:
    - {height: [-0.2, -0.1, 0.1, 0.2, 0.4, 0.8]}   # metres; + moves up

experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle, targets: [height-0.20, height+0.20, height+0.80]}
