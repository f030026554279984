"""Batched replicas against one system of the same particle count, in one process,
alternating (issue 19's replica target): 10 x 1000 rings (the campaign's settled N = 1000
replicas at t = 6000, stacked 4 + 4 + 2) against 1 x 10^4 rings (replica 0 of the campaign's
N = 10^4 checkpoint), both 10^5 particles, compiled float32.

    git show HEAD:<N=1000 checkpoint> > /tmp/ck1k.pt; git show HEAD:<N=10^4 one> > /tmp/ck10k.pt
    python benchmarks/issue19/replicas_vs_single.py THREADS ROUNDS

Prints the step kernel alone (no rebuild; median of 5-call means) and whole runs of
200 steps (rebuilds included), alternating which goes first.
"""

import sys
import time

import torch

from torchrings.params import ModelParams
from torchrings.simulation import Simulation
from torchrings.state import RingState, stack_replicas

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 1)
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 10


def load(path: str) -> RingState:
    return RingState.from_state_dict(torch.load(path, weights_only=False)["sim"]["state"])


small = load("/tmp/ck1k.pt")
parts = [small.replica(b) for b in (0, 1, 2, 3, 0, 1, 2, 3, 0, 1)]
states = {"10 x 1000": (stack_replicas(parts), 1000),
          "1 x 10^4": (load("/tmp/ck10k.pt").replica(0), 10000)}
sims = {}
for name, (st, N) in states.items():
    sim = Simulation(ModelParams(N=N, Pe=0.4, Lambda=10.0), st, seed=7, compile=True)
    sim.run(400)  # compile, settle the table's capacity
    sims[name] = sim


def order(r):
    return list(sims) if r % 2 == 0 else list(sims)[::-1]


ts = {k: [] for k in sims}
for r in range(2 * rounds):
    for k in order(r):
        sim = sims[k]
        s, nl = sim.state, sim.nlist
        t0 = time.perf_counter()
        for _ in range(5):
            sim._step_fn(s.positions, s.theta, sim._noise(), nl.reference,
                         sim.step_pairs.tensors(), sim._lam_rows, sim._v0, sim._noise_r, sim._k)
        ts[k].append((time.perf_counter() - t0) / 5)
for k, v in ts.items():
    v.sort()
    print(f"step kernel {k:9s}: median {v[len(v) // 2] * 1e3:.2f} ms, min {v[0] * 1e3:.2f} ms "
          f"(capacity {sims[k].step_pairs.capacity})")
ts = {k: [] for k in sims}
b0 = {k: sims[k].nlist.n_builds for k in sims}
for r in range(rounds):
    for k in order(r):
        t0 = time.perf_counter()
        sims[k].run(200)
        ts[k].append(time.perf_counter() - t0)
for k, v in ts.items():
    P = sims[k].state.n_particles
    print(f"whole run   {k:9s}: {200 * len(v) * P / sum(v):.3e} particle-steps/s over "
          f"{len(v)} x 200 steps, rebuilds {sims[k].nlist.n_builds - b0[k]}")
