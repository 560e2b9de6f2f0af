# @package _global_
# A cell of the paper experiment (conf/experiment/paper.yaml): controller mpc, perturbation none, tesla_model3.
defaults:
  - override /controller: mpc
  - override /perturb: none
  - override /vehicle: tesla_model3
