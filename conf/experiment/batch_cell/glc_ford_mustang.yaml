# @package _global_
# A job of experiment=paper_batched: glc on ford_mustang, no perturbation (the paper's Table VI).
defaults:
  - override /controller: glc
  - override /vehicle: ford_mustang
run:
  row_perturbs: [none]
