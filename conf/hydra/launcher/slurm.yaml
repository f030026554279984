# SLURM through hydra-submitit-launcher (pip install -e ".[slurm]"): one SLURM array
# task per job, one GPU each. Select with `hydra/launcher=slurm`, e.g.
#   python -m torchrings.run -m hydra/launcher=slurm device=cuda hydra.launcher.partition=gpu \
#       +experiment=fig3
# (`device=cuda` must be given: a launcher preset cannot set a job key, see docs/cluster.md).
# Every key is a Hydra override: hydra.launcher.timeout_min=720, hydra.launcher.mem_gb=32, ...
#
# Time limits and preemption: SLURM sends USR2 `signal_delay_s` before the time limit; the
# runner writes a checkpoint at the next step boundary and hands the signal to submitit,
# which requeues the job (`scontrol requeue`, same job id, same arguments); the requeued
# job resumes from that checkpoint in the same job directory. A job may be requeued on
# timeout `max_num_timeout` times (preemptions do not count).
defaults:
  - submitit_slurm
  - _self_

# --- resources of one job (one simulation, possibly with batched replicas)
partition: null          # null = the cluster's default partition; e.g. gpu
timeout_min: 240         # wall-clock limit per SLURM job (sbatch --time); requeue continues
gpus_per_node: 1         # sbatch --gpus-per-node; or set gres: "gpu:1" and this to null
cpus_per_task: 4
mem_gb: 16
nodes: 1
tasks_per_node: 1        # the runner is one process; never more than 1
# qos, account, constraint, exclude, comment: as your cluster requires (null = unset)

# --- requeue on timeout and preemption
signal_delay_s: 120      # USR2 this many seconds before the limit (checkpoint + requeue)
max_num_timeout: 20      # requeues after a time limit: 20 x 4 h of compute per job
additional_parameters:
  requeue: true          # sbatch --requeue: SLURM may requeue it after a preemption

# --- bookkeeping
name: torchrings
array_parallelism: 256   # jobs of one sweep running at once
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
setup:                   # run in the sbatch script before srun
  - export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK
