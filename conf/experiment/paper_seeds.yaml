# @package _global_
# The paper's evaluation with the GLC over five seeds (issue 14): experiment=paper_offset_free whose
# GLC jobs run their cells over controller seeds 0-4 (batch_cell glc_<car>_seeds). MPC and Stanley
# are deterministic: one run per cell. The report: each GLC cell the median of its seeds, its range
# and worst seed; the figures a band over the seeds.
#   python launch/run.py +experiment=paper_seeds
defaults:
  - paper_offset_free
  - _self_

hydra:
  sweep:
    dir: outputs/experiments/paper_seeds/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      +experiment/batch_cell: glc_tesla_model3_seeds,mpc_tesla_model3,mpc_offset_free_tesla_model3,stanley_tesla_model3,glc_toyota_prius_seeds,glc_ford_mustang_seeds
