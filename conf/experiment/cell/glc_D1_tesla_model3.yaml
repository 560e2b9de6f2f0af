# @package _global_
# A cell of the paper experiment (conf/experiment/paper.yaml): controller glc, perturbation D1, tesla_model3.
defaults:
  - override /controller: glc
  - override /perturb: D1
  - override /vehicle: tesla_model3
