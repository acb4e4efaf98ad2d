# What recipes/paper_table1.yaml (LSS) and recipes/paper_table1_cvt.yaml (CVT) share: the six
# targets of the paper's Table 1, every experiment, three seeds, pitch_sweep's training settings.
# Each of the two files adds its model; run those, not this one.

include: base.yaml
seeds: [0, 1, 2]

train:                           # as recipes/pitch_sweep.yaml
  batch_size: 8
  max_steps: 700
  lr: 3.0e-3
  schedule: onecycle

data:
  options:
    lidar: true                  # the Worldsheet synthesizer's depth supervision (Eq. 2)

synthesizers:
  homography: {name: homography, options: {}}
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
  # The paper trains with 25%, 50% and 100% of the source frames re-rendered and reports the best;
  # here the report picks the best per target on data.val_split (training towns), never on test.
  - {kind: nvs, synthesizer: homography, fractions: [0.25, 0.5, 1.0]}
  - {kind: nvs, synthesizer: worldsheet, fractions: [0.25, 0.5, 1.0]}   # the paper's "Ours"
  - {kind: nvs, name: nvs_multi, synthesizer: homography, fractions: [0.5], multi_rig: true}
  - {kind: oracle}
