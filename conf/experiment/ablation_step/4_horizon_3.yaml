# @package _global_
# Ablation step: + the loss after a 3-step GVM rollout
defaults:
  - /experiment/ablation_step/_glc_rows
  - _self_
controller:
  error: lateral
  desired: lookahead
  lookahead_steps: 3.0
  horizon_steps: 3
