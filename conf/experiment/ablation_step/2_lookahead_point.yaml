# @package _global_
# Ablation step: + the desired point interpolated v t_s ahead instead of Algorithm 1's
defaults:
  - /experiment/ablation_step/1_lateral_error
  - _self_
controller:
  desired: lookahead
  lookahead_steps: 1.0
