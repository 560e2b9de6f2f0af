# A short smoke run: 300 steps (30 s of driving), no progress bar.
defaults:
  - schema_run
  - _self_
max_steps: 300
progress: false
