# A SLURM cluster through submitit (pip install -e '.[cluster]'): one array task per job, one CPU
# each (runs use one torch thread). The sweep folder must be on a file system the nodes share.
#   python launch/run.py +experiment=paper hydra/launcher=slurm hydra.launcher.partition=cpu
# Environment of the nodes: GLC_TRACKS_DIR must point at the track folder there (or the tracks
# are downloaded into each node's cache); GLC_SLURM_PARTITION / GLC_SLURM_ACCOUNT set the defaults
# below. Any sbatch option not listed: hydra.launcher.additional_parameters={mail-type:END}.
defaults:
  - submitit_slurm
  - _self_

timeout_min: 60  # a GLC lap of the longest track runs ~2-3 min on one core; MPC a few minutes
cpus_per_task: 1
tasks_per_node: 1
nodes: 1
mem_gb: 4
partition: ${oc.env:GLC_SLURM_PARTITION,null}
account: ${oc.env:GLC_SLURM_ACCOUNT,null}
array_parallelism: 64
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
setup:
  - export OMP_NUM_THREADS=1
  - export MKL_NUM_THREADS=1
