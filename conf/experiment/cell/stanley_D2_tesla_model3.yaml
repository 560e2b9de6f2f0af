# @package _global_
# A cell of the paper experiment (conf/experiment/paper.yaml): controller stanley, perturbation D2, tesla_model3.
defaults:
  - override /controller: stanley
  - override /perturb: D2
  - override /vehicle: tesla_model3
