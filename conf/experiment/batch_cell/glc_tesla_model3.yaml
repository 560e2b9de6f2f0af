# @package _global_
# A job of experiment=paper_batched: glc on tesla_model3, the six tracks x {none, D1, D2} as the 18 rows of one env.
defaults:
  - override /controller: glc
  - override /vehicle: tesla_model3
run:
  rows:
    track: [montreal, sao_paulo, barcelona, kyalami, yas_marina, melbourne]
    perturb: [none, D1, D2]
