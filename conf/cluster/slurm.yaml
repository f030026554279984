# @package _global_
# A SLURM cluster with one GPU per job: the submitit SLURM launcher (hydra/launcher=slurm)
# and device=cuda inside each job. Use:  python -m torchrings.run -m +cluster=slurm ...
# (a launcher preset alone cannot set job keys; this config group can).
defaults:
  - override /hydra/launcher: slurm
device: cuda
