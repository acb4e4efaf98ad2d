# The paper's height sweep (Figure 3): 0..30 in every 3 in (0.0762 m), an oracle per target.
include: base.yaml
name: paper_height_sweep
rigs:
  sweeps:
    - {height: [0.0762, 0.1524, 0.2286, 0.3048, 0.381, 0.4572, 0.5334, 0.6096, 0.6858, 0.762]}
experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: nvs, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
synthesizers:
  homography: {name: homography, options: {}}
