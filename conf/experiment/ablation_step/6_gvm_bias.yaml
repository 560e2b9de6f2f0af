# @package _global_
# Ablation step: + the GVM's additive bias channel
defaults:
  - /experiment/ablation_step/5_rate_term
  - _self_
controller:
  gvm_bias: true
