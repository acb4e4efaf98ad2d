# The paper's yaw sweep (Figure 3): -20..20 deg every 4 deg, an oracle per target, at GPU scale.
include: base.yaml
name: paper_yaw_sweep
rigs:
  sweeps:
    - {yaw: {from: -20, to: 20, step: 4}}
experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
synthesizers:
  homography: {name: homography, options: {}}
