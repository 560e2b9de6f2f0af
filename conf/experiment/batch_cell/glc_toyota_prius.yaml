# @package _global_
# A job of experiment=paper_batched: glc on toyota_prius, the six tracks without perturbation as the rows of one env (Table VI).
defaults:
  - override /controller: glc
  - override /vehicle: toyota_prius
run:
  rows:
    track: [montreal, sao_paulo, barcelona, kyalami, yas_marina, melbourne]
    perturb: [none]
