# Entry config of launch/pretrain.py: the run config with controller=glc.
defaults:
  - config
  - override controller: glc
  - _self_

hydra:
  run:
    dir: outputs/pretrain/${now:%Y-%m-%d_%H-%M-%S}_${vehicle.name}_${plant.name}
  sweep:
    dir: outputs/pretrain/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${vehicle.name}_${plant.name}
