# @package _global_
# A job of experiment=paper_batched: mpc on tesla_model3, one env row per perturbation.
defaults:
  - override /controller: mpc
  - override /vehicle: tesla_model3
run:
  row_perturbs: [none, D1, D2]
