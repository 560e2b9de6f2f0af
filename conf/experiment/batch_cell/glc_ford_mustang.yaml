# @package _global_
# A job of experiment=paper_batched: glc on ford_mustang, the six tracks without perturbation as the rows of one env (Table VI).
defaults:
  - override /controller: glc
  - override /vehicle: ford_mustang
run:
  rows:
    track: [montreal, sao_paulo, barcelona, kyalami, yas_marina, melbourne]
    perturb: [none]
