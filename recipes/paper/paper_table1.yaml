# Table 1 of the paper at its scale: six targets, NVS at 25%, 50% and 100% of the source frames.
include: base.yaml
name: paper_table1_gpu

data:
  options:
    lidar: true                  # the Worldsheet synthesizer's depth supervision
rigs:
  targets:
    - {perturb: {pitch: -10}}
    - {perturb: {pitch: -5}}
    - {perturb: {pitch: 5}}
    - {perturb: {depth: 1.5}}
    - {perturb: {height: 0.2}}
    - {perturb: {height: 0.8}}
experiments:
  - {kind: source}
  - {kind: source_star}
  - {kind: extrinsic_aug}
  - {kind: nvs, synthesizer: homography, fractions: [0.25, 0.5, 1.0]}
  - {kind: nvs, synthesizer: worldsheet, fractions: [0.25, 0.5, 1.0]}   # the paper's "Ours"
  - {kind: nvs, name: nvs_multi, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
synthesizers:
  homography: {name: homography, options: {}}
  worldsheet: {name: worldsheet, options: {max_steps: 20000, batch_size: 8}}   # 33x33 in the paper: --set
