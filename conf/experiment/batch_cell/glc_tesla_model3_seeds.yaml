# @package _global_
# glc_tesla_model3 over five controller seeds (issue 14): its rows times run.rows.seed, one learner per
# (cell, seed); the seeds without a checkpoint pre-train together first. The report shows each
# cell as the median of its seeds with their range.
defaults:
  - glc_tesla_model3
  - _self_
run:
  rows:
    seed: [0, 1, 2, 3, 4]
