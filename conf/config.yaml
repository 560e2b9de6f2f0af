# Entry config of launch/run.py. Pick options per group on the command line, e.g.
#   python launch/run.py controller=stanley track=kyalami perturb=D1 plant=dynamic
defaults:
  - config_schema
  - controller: stanley
  - track: montreal
  - vehicle: tesla_model3
  - plant: dynamic
  - perturb: none
  - run: default
  - logger: default
  - _self_

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${controller.name}_${track.name}_${perturb_dirname:${perturb}}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    # the vehicle too, so the cells of Table VI (one controller, three cars) do not collide
    subdir: ${hydra.job.num}_${controller.name}_${track.name}_${perturb_dirname:${perturb}}_${vehicle.name}_${plant.name}
  job:
    chdir: false
  callbacks:
    # first here, so it runs last at the end of a sweep: names the failed jobs, exits 1 if any
    sweep_summary:
      _target_: glc_torchrl.results.SweepSummary
    # an unwritable or already used output folder is refused before Hydra writes into it
    output_dir_check:
      _target_: glc_torchrl.results.OutputDirCheck
    # value ranges and combinations, right after composition (a sweep checks each job in the task)
    run_config_check:
      _target_: envs.run_checks.RunConfigCheck
