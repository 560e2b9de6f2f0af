# @package _global_
# Ablation step: + the point 3 v t_s ahead
defaults:
  - /experiment/ablation_step/2_lookahead_point
  - _self_
controller:
  lookahead_steps: 3.0
