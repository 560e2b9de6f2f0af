defaults:
  - schema_perturb
  - _self_
name: pose_noise
