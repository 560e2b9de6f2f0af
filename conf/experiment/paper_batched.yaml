# @package _global_
# The paper's whole evaluation (the 66 cells of experiment=paper) in batched mode: 5 jobs, one per
# (controller, car), each running its tracks and perturbations as the rows of one env (run.rows;
# the GLC keeps one independent learner per row). Each row writes the results a one-job-per-cell
# run writes (rows/<i>_<track>_<perturb>_<vehicle>/), equal to it to the rounding rule
# (tests/test_run.py), so the report is the same.
#   python launch/run.py +experiment=paper_batched
defaults:
  - override /hydra/launcher: parallel

hydra:
  mode: MULTIRUN
  sweep:
    dir: outputs/experiments/paper_batched/${now:%Y-%m-%d_%H-%M-%S}
    # a job holds many tracks and perturbations (its rows/ name each cell)
    subdir: ${hydra.job.num}_${controller.name}_${vehicle.name}_${plant.name}_rows
  callbacks:
    report:
      _target_: glc_torchrl.report.ReportCallback
      enabled: true
      figures: true
  sweeper:
    params:
      +experiment/batch_cell: glc_tesla_model3,mpc_tesla_model3,stanley_tesla_model3,glc_toyota_prius,glc_ford_mustang

run:
  progress: false
logger:
  results_json: true
  trace_csv: true
  mcap: false
