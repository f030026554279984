# @package _global_
# Paper Fig. 3 at low Pe and Lambda <= 1, on common starts. There the mixed state is
# slow or trapped, so a replica's gamma stays near the value of its own random start,
# and the spread of the starts (+-0.03) hides the ordering in Lambda. Here the five
# Lambda <= 1 values run from the same start (replica_seed repeats a seed offset), for
# two starts (seeds 1000, 1001 at seed = 0); fig3.py averages them with the other
# seeds and compares Lambda values paired by start.
# Run:  python -m torchrings.run -m +experiment=fig3_common_start
N: 500
f: 0.3
init: mixed
replicas: 10
replica_Lambda: [0.1, 0.3, 0.5, 0.8, 1.0, 0.1, 0.3, 0.5, 0.8, 1.0]
replica_seed: [1000, 1000, 1000, 1000, 1000, 1001, 1001, 1001, 1001, 1001]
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
      Pe: 0.1,0.2
