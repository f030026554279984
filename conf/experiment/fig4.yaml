# @package _global_
# Paper Fig. 4 (a, c): coarsening at Lambda = 10, 30:70, three Pe. The paper used
# N = 10^4 rings; override N for smaller machines (N is part of the job identity).
# Run:      python -m torchrings.run -m +experiment=fig4
# Analyse:  python experiments/fig4.py
N: 10000
f: 0.3
Lambda: 10.0
init: mixed
t_max: 2000
log_every: 1
frame_every: 100
snapshot_every: 100
checkpoint_every: 20
# long runs that settle: the adaptive skin (a performance knob, not part of the job
# identity; benchmarks/RESULTS.md, "Adaptive skin")
skin_steps: 20
out: outputs/fig4
hydra:
  sweeper:
    params:
      Pe: 0.2,0.4,0.8
