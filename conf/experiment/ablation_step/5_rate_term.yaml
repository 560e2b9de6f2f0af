# @package _global_
# Ablation step: + the steering-rate term in the loss
defaults:
  - /experiment/ablation_step/4_horizon_3
  - _self_
controller:
  rate_weight: 3.0e-3
