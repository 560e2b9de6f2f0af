# @package _global_
# A robustness study beyond the paper: the three controllers on the six tracks (tesla_model3,
# plant=dynamic) under 17 perturbations and none, each (controller, half of the tracks) one job whose
# rows are its tracks x the conditions (run.rows). Its report (docs/results/robustness/) has heat
# maps and a table per controller and condition, each controller's breaking points and, for the
# mid-lap friction drops, the time until the lateral error is back under 0.05 m for good.
#   python launch/run.py +experiment=robustness
#   python launch/report.py outputs/experiments/robustness/<date>      # the report again
# Mid-lap: onset_s = 220 s is 41-51 % of the six reference laps (431.6-530.5 s), ramp 2 s.
defaults:
  - override /hydra/launcher: parallel

hydra:
  mode: MULTIRUN
  sweep:
    dir: outputs/experiments/robustness/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${controller.name}_${vehicle.name}_${plant.name}_rows
  callbacks:
    report:
      _target_: glc_torchrl.report.ReportCallback
      enabled: true
      figures: true
      study: robustness
  sweeper:
    params:
      controller: mpc,glc,stanley
      run.rows.track: "[montreal,sao_paulo,barcelona],[kyalami,yas_marina,melbourne]"

run:
  progress: false
  rows:
    perturb:
      - none
      - steer_offset(offset_deg=-3)
      - steer_offset(offset_deg=-1.5)
      - steer_offset(offset_deg=1.5)
      - steer_offset(offset_deg=3)
      - friction(scale=0.8)
      - friction(scale=0.6)
      - friction(scale=0.5)
      - friction(scale=0.4)
      - friction(scale=0.8,onset_s=220,ramp_s=2)
      - friction(scale=0.6,onset_s=220,ramp_s=2)
      - friction(scale=0.5,onset_s=220,ramp_s=2)
      - friction(scale=0.4,onset_s=220,ramp_s=2)
      - actuator_delay(delay_s=0.05)
      - actuator_delay(delay_s=0.1)
      - actuator_delay(delay_s=0.2)
      - mass(scale=1.3)
      - pose_noise
logger:
  results_json: true
  trace_csv: true
  mcap: false
