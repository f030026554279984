# @package _global_
# Paper Fig. 4 (b, d): coarsening at Lambda = 10, Pe = 0.4, for type ratios
# 30:70, 40:60 and 50:50 (50:50 percolates and coarsens faster).
# Run:      python -m torchrings.run -m +experiment=fig4_ratio
N: 10000
Pe: 0.4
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
      f: 0.3,0.4,0.5
