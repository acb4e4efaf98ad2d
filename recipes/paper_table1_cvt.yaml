# Table 1 of the paper with Cross View Transformers, as the paper ran it beside LSS.
#
#   vrkit run recipes/paper_table1_cvt.yaml     # outputs in runs/paper_table1_cvt
#
# Everything as recipes/paper_table1.yaml (recipes/paper_table1_common.yaml: targets, experiments, three seeds, the NVS fraction
# picked on the validation split) but the model: the compact CVT (plugins/vrkit_cvt: vrkit's small
# CVT for CPUs, cross-view attention at strides 8 and 16, trained from scratch with pitch_sweep's
# training settings). The prepared frames, Worldsheet fits and
# transforms are the same work as LSS's, so running both recipes into one folder
# (--out runs/paper_table1) renders and fits once.

include: paper_table1_common.yaml
name: paper_table1_cvt

model:
  name: cvt
  options: {}
