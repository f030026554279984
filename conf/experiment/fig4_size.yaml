# @package _global_
# Finite size of Fig. 4 (issue 14, item 2): Lambda = 10, 30:70, N = 3000, four replicas
# of each Pe (0.2, 0.4, 0.8), to set beside N = 1000 (four replicas at Pe = 0.4:
# +experiment=fig4 N=1000 replicas=4) and N = 10^4 (+experiment=fig4 Pe=0.4).
# fig4.py pools the replicas of each (N, Pe, f) over jobs (a seed counted once) and
# writes the effective exponents per N to fig4_local_slopes.csv.
# Run:      python -m torchrings.run -m +experiment=fig4_size
# Analyse:  python experiments/fig4.py --runs outputs/fig4 --t-min 600
N: 3000
f: 0.3
Lambda: 10.0
init: mixed
replicas: 4
t_max: 6000
log_every: 1
frame_every: 100
snapshot_every: 500
checkpoint_every: 50
# long runs that settle: the adaptive skin (a performance knob, not part of the job
# identity; benchmarks/RESULTS.md, "Adaptive skin")
skin_steps: 20
out: outputs/fig4
hydra:
  sweeper:
    params:
      Pe: 0.2,0.4,0.8
