# @package _global_
# Table II of the paper: GLC, MPC and Stanley on the six tracks, no perturbation (18 jobs).
#   python launch/run.py +experiment=table2           (or -m +experiment=table2)
# Jobs run in parallel on this machine (hydra/launcher=parallel, GLC_N_JOBS workers, default all
# cores); hydra/launcher=slurm or ray_local on the command line sends them elsewhere. The report
# (glc_torchrl.report) is written into the sweep folder at the end; hydra.callbacks.report.enabled=false
# skips it, python launch/report.py <sweep folder> writes it again.
defaults:
  - override /hydra/launcher: parallel

hydra:
  mode: MULTIRUN
  sweep:
    dir: outputs/experiments/table2/${now:%Y-%m-%d_%H-%M-%S}
  callbacks:
    report:  # report.md, table*.csv, figures/ in the sweep folder when the sweep ends
      _target_: glc_torchrl.report.ReportCallback
      enabled: true
      figures: true
  sweeper:
    params:
      controller: glc,mpc,stanley
      track: montreal,sao_paulo,barcelona,kyalami,yas_marina,melbourne
      perturb: none
      vehicle: tesla_model3

run:
  progress: false
logger:  # results.json and trace.csv (the report's tables and figures); no MCAP
  results_json: true
  trace_csv: true
  mcap: false
