# @package _global_
# The reference of experiment=ablation: the paper's MPC on the same 18 cells (deterministic: one run each).
defaults:
  - override /controller: mpc
  - override /vehicle: tesla_model3
run:
  rows:
    track: [montreal, sao_paulo, barcelona, kyalami, yas_marina, melbourne]
    perturb: [none, D1, D2]
