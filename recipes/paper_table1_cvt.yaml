# Table 1 of the paper with Cross View Transformers, as the paper ran it beside LSS.
#
#   vrkit run recipes/paper_table1_cvt.yaml     # outputs in runs/paper_table1_cvt
#
# Everything as recipes/paper_table1.yaml (recipes/paper_table1_common.yaml: targets,
# experiments, three seeds, the NVS fraction picked on the validation split) but the model: the
# compact CVT (plugins/vrkit_cvt: vrkit's small CVT for CPUs, cross-view attention at strides 8
# and 16, trained from scratch with pitch_sweep's batch and step count and its own learning rate,
# chosen on the validation split below). The prepared frames, Worldsheet fits and transforms are
# the same work as LSS's: give both runs one stage store and they render and fit once, each
# writing its own report:
#
#   vrkit run recipes/paper_table1_cvt.yaml --set outputs.stages=runs/paper_table1/stages

include: paper_table1_common.yaml
name: paper_table1_cvt

model:
  name: cvt
  options: {}

train:
  # Chosen for the compact CVT on the validation split (held-out drives of the training towns),
  # never on test data: benchmarks/choose_on_val.py --recipe recipes/paper_table1_cvt.yaml, source
  # model, seed 0, one-cycle. Validation IoU at 700 steps: lr 1e-3 0.171, 3e-3 0.132, 1e-2 0.130;
  # at lr 1e-3, 1000 steps 0.165. One training takes about 260 s here (LSS: about 110 s).
  lr: 1.0e-3

trainer:
  # Pinned, not `auto`: this table takes longer than one session on two cores (45 trainings per
  # seed), so its seeds are run on whichever machine a session gets, and `vrkit report --results`
  # joins them. `auto` resolves to bf16-mixed on a CPU with AMX and to float32 on one without,
  # which are different stage keys, so seeds from two such machines would never join. Float32 is
  # the same computation on both, up to rounding: the CPU kernels differ by instruction set
  # (AVX-512 or AVX2), so a rerun elsewhere is not bit for bit the same model, as another seed is
  # not. (The learning rate above was chosen in bf16-mixed.)
  precision: 32-true
