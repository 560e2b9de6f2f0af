# @package _global_
# Ablation step: + the loss after a 3-step GVM rollout
defaults:
  - /experiment/ablation_step/3_lookahead_3
  - _self_
controller:
  horizon_steps: 3
