# @package _global_
# Ablation step: + the steering-rate term in the loss
defaults:
  - /experiment/ablation_step/_glc_rows
  - _self_
controller:
  error: lateral
  desired: lookahead
  lookahead_steps: 3.0
  horizon_steps: 3
  rate_weight: 3.0e-3
