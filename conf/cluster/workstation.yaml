# @package _global_
# A multi-core workstation: the joblib pool (hydra/launcher=pool), one torch thread per
# job and one job per core. Use:  python -m torchrings.run -m +cluster=workstation ...
defaults:
  - override /hydra/launcher: pool
threads: 1
