# @package _global_
# What every GLC step of experiment=ablation shares: the GLC on the Tesla, the six tracks x
# {none, D1, D2} as the rows of one env, over controller seeds 0-4, every setting from the paper's.
defaults:
  - override /controller: glc
  - override /vehicle: tesla_model3
controller:
  variant: paper
run:
  rows:
    track: [montreal, sao_paulo, barcelona, kyalami, yas_marina, melbourne]
    perturb: [none, D1, D2]
    seed: [0, 1, 2, 3, 4]
