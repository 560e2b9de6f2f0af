# @package _global_
# A cell of the paper experiment (conf/experiment/paper.yaml): controller glc, no perturbation, ford_mustang.
defaults:
  - override /controller: glc
  - override /perturb: none
  - override /vehicle: ford_mustang
