# @package _global_
# The paper's whole evaluation (Tables II-VI; Table III from the same runs): 66 jobs =
# six tracks x {glc, mpc, stanley} x {none, D1, D2} on the Tesla Model 3, plus GLC on the Toyota
# Prius and the Ford Mustang without perturbation. The basic sweeper only makes cartesian
# products, so the 11 (controller, perturbation, car) combinations are the options of
# experiment/cell, swept against the tracks.
#   python launch/run.py +experiment=paper           (or -m +experiment=paper)
# Jobs run in parallel on this machine (hydra/launcher=parallel, GLC_N_JOBS workers, default all
# cores); hydra/launcher=slurm or ray_local on the command line sends them elsewhere. The report
# (glc_torchrl.report) is written into the sweep folder at the end; hydra.callbacks.report.enabled=false
# skips it, python launch/report.py <sweep folder> writes it again.
defaults:
  - override /hydra/launcher: parallel

hydra:
  mode: MULTIRUN
  sweep:
    dir: outputs/experiments/paper/${now:%Y-%m-%d_%H-%M-%S}
  callbacks:
    report:  # report.md, table*.csv, figures/ in the sweep folder when the sweep ends
      _target_: glc_torchrl.report.ReportCallback
      enabled: true
      figures: true
  sweeper:
    params:
      +experiment/cell: glc_none_tesla_model3,mpc_none_tesla_model3,stanley_none_tesla_model3,glc_D1_tesla_model3,mpc_D1_tesla_model3,stanley_D1_tesla_model3,glc_D2_tesla_model3,mpc_D2_tesla_model3,stanley_D2_tesla_model3,glc_none_toyota_prius,glc_none_ford_mustang
      track: montreal,sao_paulo,barcelona,kyalami,yas_marina,melbourne

run:
  progress: false
logger:  # results.json and trace.csv (the report's tables and figures); no MCAP
  results_json: true
  trace_csv: true
  mcap: false
