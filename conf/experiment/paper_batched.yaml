# @package _global_
# The paper's whole evaluation (the 66 cells of experiment=paper) in batched mode: 30 jobs, each
# runs the perturbations of one (controller, car, track) as rows of one batched env
# (run.row_perturbs; the GLC keeps one independent learner per row). Each row writes the results a
# one-job-per-cell run writes (rows/<i>_<perturb>/), equal to it (tests/test_run.py), so the
# report is the same.
#   python launch/run.py +experiment=paper_batched
defaults:
  - override /hydra/launcher: parallel

hydra:
  mode: MULTIRUN
  sweep:
    dir: outputs/experiments/paper_batched/${now:%Y-%m-%d_%H-%M-%S}
  callbacks:
    report:
      _target_: glc_torchrl.report.ReportCallback
      enabled: true
      figures: true
  sweeper:
    params:
      +experiment/batch_cell: glc_tesla_model3,mpc_tesla_model3,stanley_tesla_model3,glc_toyota_prius,glc_ford_mustang
      track: montreal,sao_paulo,barcelona,kyalami,yas_marina,melbourne

run:
  progress: false
logger:
  results_json: true
  trace_csv: true
  mcap: false
