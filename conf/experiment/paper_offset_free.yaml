# @package _global_
# The paper's whole evaluation (experiment=paper_batched, 5 jobs) plus the offset-free MPC (ours,
# controller=mpc_offset_free) on the same 18 Tesla cells, a sixth job; the report puts it beside the
# paper's MPC (its own table, VII) and in the figures.
#   python launch/run.py +experiment=paper_offset_free
defaults:
  - paper_batched
  - _self_

hydra:
  sweep:
    dir: outputs/experiments/paper_offset_free/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      +experiment/batch_cell: glc_tesla_model3,mpc_tesla_model3,mpc_offset_free_tesla_model3,stanley_tesla_model3,glc_toyota_prius,glc_ford_mustang
