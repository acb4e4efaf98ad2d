# The measurement behind docs/preview.md: recipes/preview.yaml over three seeds, on pitch_sweep's
# eight pitch changes and Table 1's six targets, and on four rig changes that no goal names (a yaw,
# a roll, a sideways shift and a pitch with a height change), which check that what lowers the
# error on the named targets is not fitted to them.
#
#   vrkit run recipes/preview_study.yaml --parallel 2      # outputs in runs/preview_study
#   python benchmarks/preview_error.py recipes/preview_study.yaml --out runs/preview_study
#
# About 20 minutes on two free cores (docs/preview.md has the measured time).

include: preview.yaml
name: preview_study
seeds: [0, 1, 2]

rigs:
  sweeps:
    - {pitch: [-8, -4, -2, -1, 1, 2, 4, 8]}
  targets:
    - {perturb: {pitch: -10}}                # Table 1: pitch-10
    - {perturb: {pitch: -5}}                 # pitch-5
    - {perturb: {pitch: 5}}                  # pitch+5
    - {perturb: {height: 0.2}}               # height+0.20
    - {perturb: {height: 0.8}}               # height+0.80
    - {perturb: {depth: 1.5}}                # depth+1.50
    - {perturb: {yaw: 6}}                    # held out: yaw+6
    - {perturb: {roll: 4}}                   # roll+4
    - {perturb: {lateral: 0.5}}              # lateral+0.50
    - {perturb: {pitch: -4, height: 0.4}}    # pitch-4_height+0.40

experiments:
  - {kind: source}
  - {kind: preview, synthesizer: homography}
  - {kind: preview, synthesizer: worldsheet,
     targets: [height+0.20, height+0.80, depth+1.50, lateral+0.50, pitch-4_height+0.40]}
