# @package _global_
# A cell of the paper experiment (conf/experiment/paper.yaml): controller glc, no perturbation, toyota_prius.
defaults:
  - override /controller: glc
  - override /perturb: none
  - override /vehicle: toyota_prius
