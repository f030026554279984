# @package _global_
# Paper Fig. 3, low-Pe segregated starts: "for Pe <= 0.2 and Lambda > 1 [the system]
# remains trapped close to the initial configuration, so we employed the segregated
# state as the initial condition". Run:  python -m torchrings.run -m +experiment=fig3_segregated
N: 500
f: 0.3
init: segregated
replicas: 5
replica_Lambda: [1.5, 2.0, 3.0, 5.0, 10.0]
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
