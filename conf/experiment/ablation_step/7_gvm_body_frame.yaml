# @package _global_
# Ablation step: + the GVM correction in the car's frame (= controller.variant=improved)
defaults:
  - /experiment/ablation_step/6_gvm_bias
  - _self_
controller:
  gvm_frame: body
