# @package _global_
# Ablation step: + the desired point interpolated v t_s ahead instead of Algorithm 1's
defaults:
  - /experiment/ablation_step/_glc_rows
  - _self_
controller:
  error: lateral
  desired: lookahead
  lookahead_steps: 1.0
