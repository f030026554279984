# @package _global_
# Paper Fig. 2: N = 1000, 30:70, Pe = 0.4, Lambda in {0.1, 1, 1.5, 10}, mixed start,
# replicas for the spread. Run:  python -m torchrings.run -m +experiment=fig2
# Analyse:                       python experiments/fig2.py
N: 1000
f: 0.3
Pe: 0.4
init: mixed
replicas: 3
t_max: 500
log_every: 1
frame_every: 25
snapshot_every: 50
checkpoint_every: 25
out: outputs/fig2
hydra:
  sweeper:
    params:
      Lambda: 0.1,1,1.5,10
