# @package _global_
# A job of experiment=paper_batched: glc on toyota_prius, no perturbation (the paper's Table VI).
defaults:
  - override /controller: glc
  - override /vehicle: toyota_prius
run:
  row_perturbs: [none]
