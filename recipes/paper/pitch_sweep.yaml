# The paper's pitch sweep (Figure 3): -20..20 deg every 4 deg, an oracle per target, at GPU scale.
include: base.yaml
name: paper_pitch_sweep
rigs:
  sweeps:
    - {pitch: {from: -20, to: 20, step: 4}}   # 0 is the source rig and is left out of the targets
experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
synthesizers:
  homography: {name: homography, options: {}}
