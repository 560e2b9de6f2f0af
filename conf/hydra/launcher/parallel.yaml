# Jobs of a sweep in parallel on this machine: the joblib launcher (hydra-joblib-launcher), one
# job per core. GLC_N_JOBS sets the number of workers; the default -1 is joblib's "all cores"
# (it honours the CPU affinity / cgroup quota of the process).
#   python launch/run.py -m hydra/launcher=parallel perturb=none,D1,D2
#   GLC_N_JOBS=4 python launch/run.py +experiment=paper
# Each run uses one torch thread (run.num_threads), so n_jobs = cores keeps every core busy.
defaults:
  - joblib
  - _self_

n_jobs: ${oc.decode:${oc.env:GLC_N_JOBS,-1}}
