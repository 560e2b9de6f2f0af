# @package _global_
# A job of experiment=paper_batched: stanley on tesla_model3, one env row per perturbation.
defaults:
  - override /controller: stanley
  - override /vehicle: tesla_model3
run:
  row_perturbs: [none, D1, D2]
