# Table 1 of the paper: six target rigs, every experiment.
#
#   vrkit run recipes/paper_table1.yaml         # outputs in runs/paper_table1
#
# Targets: pitch -10, -5, +5 deg; depth +1.5 m; height +0.2 m and +0.8 m. Experiments: the source
# model, source* (source calibration passed with the target images), extrinsic augmentation, novel
# view synthesis with the homography synthesizer (one model per target at each of 25%, 50% and
# 100% of the source frames transformed, as the paper; the report picks the fraction per target on
# the validation split of the training towns), the multi-rig variant (one model for all six
# targets) and an oracle per target.
#
# The paper's method: nvs_worldsheet re-renders the source frames into each target with the
# Worldsheet synthesizer (fitted once per seed on the source training sequences, with lidar
# supervision, SSIM, per-pixel minimum and automasking), one model per target and fraction, beside
# the homography baseline.
#
# Three seeds, each with its own trainings, Worldsheet fit and transforms: 45 models per seed. At
# about 100 s per model on two free cores that is about 75 minutes per seed, four hours in all;
# it resumes where it stopped after a kill (every stage is cached). Cut it down with --set, e.g.
# --set 'seeds=[0]' or --set 'experiments[3].fractions=[0.5]'. The same table with CVT:
# recipes/paper_table1_cvt.yaml.

include: paper_table1_common.yaml
name: paper_table1

model:
  name: lss
  options: {bev_channels: 8}     # as recipes/pitch_sweep.yaml
