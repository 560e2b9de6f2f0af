defaults:
  - schema_perturb
  - _self_
name: none
