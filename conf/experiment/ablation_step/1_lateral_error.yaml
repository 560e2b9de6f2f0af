# @package _global_
# Ablation step: + the x-y error projected on the path normal
defaults:
  - /experiment/ablation_step/0_paper
  - _self_
controller:
  error: lateral
