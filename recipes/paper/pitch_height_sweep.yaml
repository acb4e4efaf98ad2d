# The paper's paired sweep (Figure 3): from 0 deg / 0 in to -20 deg / 30 in, every -4 deg and 6 in.
include: base.yaml
name: paper_pitch_height_sweep
rigs:
  sweeps:
    - {pitch: [-4, -8, -12, -16, -20], height: [0.1524, 0.3048, 0.4572, 0.6096, 0.762]}
experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
synthesizers:
  homography: {name: homography, options: {}}
