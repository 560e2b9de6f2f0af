# @package _global_
# A job of experiment=paper_batched: mpc_offset_free on tesla_model3 (the offset-free MPC, ours), the six tracks x {none, D1, D2} as the 18 rows of one env.
defaults:
  - override /controller: mpc_offset_free
  - override /vehicle: tesla_model3
run:
  rows:
    track: [montreal, sao_paulo, barcelona, kyalami, yas_marina, melbourne]
    perturb: [none, D1, D2]
