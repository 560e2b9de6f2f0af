# @package _global_
# The GLC ablation (issue 14): from the paper's variant to ours one setting at a time
# (experiment/ablation_step/<n>_*.yaml, each the step before plus one change), six tracks x
# {none, D1, D2} on the Tesla over controller seeds 0-4, and the paper's MPC as the reference.
# Each step has its own pre-trained checkpoints (the seeds of a step pre-train in one batch).
#   python launch/run.py +experiment=ablation
# The report (glc_torchrl/ablation.py): ablation.md / ablation.csv in the sweep folder, or
#   python launch/report.py outputs/experiments/ablation/<date> --study ablation
defaults:
  - override /hydra/launcher: parallel

hydra:
  mode: MULTIRUN
  sweep:
    dir: outputs/experiments/ablation/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra:runtime.choices.experiment/ablation_step}
  callbacks:
    report:
      _target_: glc_torchrl.report.ReportCallback
      enabled: true
      study: ablation
  sweeper:
    params:
      +experiment/ablation_step: 0_paper,1_lateral_error,2_lookahead_point,3_lookahead_3,4_horizon_3,5_rate_term,6_gvm_bias,7_gvm_body_frame,mpc

run:
  progress: false
