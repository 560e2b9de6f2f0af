# @package _global_
# Ablation step: + the point 3 v t_s ahead
defaults:
  - /experiment/ablation_step/_glc_rows
  - _self_
controller:
  error: lateral
  desired: lookahead
  lookahead_steps: 3.0
