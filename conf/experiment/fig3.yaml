# @package _global_
# Paper Fig. 3: N = 500, steady-state gamma vs Lambda for several Pe, mixed start.
# All ten Lambda values of one Pe run as batched replicas of one job (replica_Lambda).
# Run:      python -m torchrings.run -m +experiment=fig3
# and the segregated starts (low Pe, Lambda > 1):  +experiment=fig3_segregated
# Analyse:  python experiments/fig3.py
N: 500
f: 0.3
init: mixed
replicas: 10
replica_Lambda: [0.1, 0.3, 0.5, 0.8, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0]
t_max: 500
log_every: 1
frame_every: 50
snapshot_every: 100
checkpoint_every: 25
# long runs that settle: the adaptive skin (a performance knob, not part of the job
# identity; benchmarks/RESULTS.md, "Adaptive skin")
skin_steps: 20
out: outputs/fig3
hydra:
  sweeper:
    params:
      Pe: 0.1,0.2,0.4,0.8
