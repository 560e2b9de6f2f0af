# @package _global_
# A cell of the paper experiment (conf/experiment/paper.yaml): controller mpc, perturbation D1, tesla_model3.
defaults:
  - override /controller: mpc
  - override /perturb: D1
  - override /vehicle: tesla_model3
