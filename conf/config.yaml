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
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${controller.name}_${track.name}_${perturb.name}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    # the vehicle too, so the cells of Table VI (one controller, three cars) do not collide
    subdir: ${hydra.job.num}_${controller.name}_${track.name}_${perturb.name}_${vehicle.name}_${plant.name}
  job:
    chdir: false
  callbacks:
    output_dir_check:
      _target_: glc_torchrl.results.OutputDirCheck
