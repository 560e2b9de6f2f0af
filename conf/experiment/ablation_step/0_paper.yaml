# @package _global_
# Ablation step: the paper's GLC as printed (controller.variant=paper); each step is the one before (its defaults) plus this change
defaults:
  - /experiment/ablation_step/_glc_rows
  - _self_
controller:
  error: xy
