defaults:
  - schema_run
  - _self_
seed: 0
max_steps: null
batch_size: 1
steps_per_batch: 20
num_threads: 1
progress: true
