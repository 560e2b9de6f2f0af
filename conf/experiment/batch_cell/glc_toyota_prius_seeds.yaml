# @package _global_
# glc_toyota_prius over five controller seeds (issue 14): its rows times run.rows.seed, one learner per
# (cell, seed); the seeds without a checkpoint pre-train together first. The report shows each
# cell as the median of its seeds with their range.
defaults:
  - glc_toyota_prius
  - _self_
run:
  rows:
    seed: [0, 1, 2, 3, 4]
