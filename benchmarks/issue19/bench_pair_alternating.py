"""The bench's replica pair, 16 x 500 rings against 8000 rings, in one process,
alternating blocks of steps (so that a shared host's drift hits both alike; twelfth
session, issue 19). Each system is the bench's: ``torchrings.bench.equilibrate`` (1000
eager steps from ``mixed``), then compiled float32 at the engine's default skin.

    python benchmarks/issue19/bench_pair_alternating.py [THREADS] [ROUNDS] [STEPS]

Prints particle-steps/s of each (median over rounds and overall), its rebuilds, and
the step kernel alone (no rebuild).
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 8
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 60

from pair_systems import pair_systems

sims = pair_systems()

times = {k: [] for k in sims}
builds = {k: sims[k].nlist.n_builds for k in sims}
for r in range(rounds):
    for k in (list(sims) if r % 2 == 0 else list(sims)[::-1]):
        t0 = time.perf_counter()
        sims[k].run(steps)
        times[k].append(time.perf_counter() - t0)
for k, v in times.items():
    P = sims[k].state.n_particles
    med = sorted(v)[len(v) // 2]
    print(f"{k:9s}: {steps * P / med:.3e} particle-steps/s (median of {len(v)} blocks), "
          f"{steps * len(v) * P / sum(v):.3e} overall, "
          f"{sims[k].nlist.n_builds - builds[k]} rebuilds in {steps * len(v)} steps")
kern = {k: [] for k in sims}
for r in range(2 * rounds):
    for k in (list(sims) if r % 2 == 0 else list(sims)[::-1]):
        sim = sims[k]
        s, nl = sim.state, sim.nlist
        t0 = time.perf_counter()
        for _ in range(5):
            sim._step_fn(s.positions, s.theta, sim._noise(), nl.reference,
                         sim.step_pairs.tensors(), sim._lam_rows, sim._v0, sim._noise_r,
                         sim._k)
        kern[k].append((time.perf_counter() - t0) / 5)
for k, v in kern.items():
    v.sort()
    print(f"step kernel {k:9s}: median {v[len(v) // 2] * 1e3:.3f} ms, min {v[0] * 1e3:.3f} ms")
