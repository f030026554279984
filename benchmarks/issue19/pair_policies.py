"""The bench's replica pair (16 x 500 rings against 8000, :mod:`pair_systems`) with the
16 x 500 batch run under several rebuild policies at once, in one process, alternating
blocks of steps (sixteenth session, issue 19). Every policy's batch starts from the same
settled state and seed, so they follow one trajectory (to rounding) and differ only in
when which replicas are rebuilt. A policy is ``ALONG`` or ``ALONG:MOST``
(``neighbors.REBUILD_ALONG``, ``neighbors.REBUILD_MOST``; 2: never; ``default``: the
defaults).

    python benchmarks/issue19/pair_policies.py [THREADS] [ROUNDS] [STEPS] [POLICY,..]

Prints for each system: particle-steps/s (median block and overall), its build events
and replica builds, and the milliseconds per step spent rebuilding.
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 8
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 120
policies = (sys.argv[4] if len(sys.argv) > 4 else "default,0.5:2,0").split(",")

from pair_systems import pair_systems

from torchrings import neighbors
from torchrings.simulation import Simulation

DEFAULTS = (neighbors.REBUILD_ALONG, neighbors.REBUILD_MOST)


def policy(name: str) -> None:
    """Set the rebuild policy ``name``."""
    along, _, most = name.partition(":")
    neighbors.REBUILD_ALONG = DEFAULTS[0] if along == "default" else float(along)
    neighbors.REBUILD_MOST = float(most) if most else DEFAULTS[1]


pair = pair_systems()
batch = pair["16 x 500"]
sims = {"8000": (pair["8000"], "default")}
for name in policies:
    sim = Simulation(batch.params, batch.state, seed=7, skin=batch.nlist.skin,
                     compile=batch.compiled)
    sims[f"16 x 500 {name}"] = (sim, name)
spent = {k: 0.0 for k in sims}
for key, (sim, _) in sims.items():
    inner = sim.rebuild_neighbors

    def timed(at=None, replicas=None, inner=inner, key=key):
        t0 = time.perf_counter()
        inner(at=at, replicas=replicas)
        spent[key] += time.perf_counter() - t0

    sim.rebuild_neighbors = timed
for sim, name in sims.values():  # build and settle under its policy
    policy(name)
    sim.run(steps)
times = {k: [] for k in sims}
start = {k: (s.nlist.n_builds, s.nlist.n_replica_builds, spent[k]) for k, (s, _) in sims.items()}
for r in range(rounds):
    for key in (list(sims) if r % 2 == 0 else list(sims)[::-1]):
        sim, name = sims[key]
        policy(name)
        t0 = time.perf_counter()
        sim.run(steps)
        times[key].append(time.perf_counter() - t0)
total = steps * rounds
for key, v in times.items():
    sim = sims[key][0]
    P = sim.state.n_particles
    med = sorted(v)[len(v) // 2]
    b0, r0, s0 = start[key]
    print(f"{key:18s}: {steps * P / med:.3e} particle-steps/s (median of {len(v)} blocks), "
          f"{total * P / sum(v):.3e} overall; {sim.nlist.n_builds - b0} build events, "
          f"{sim.nlist.n_replica_builds - r0} replica builds in {total} steps, rebuild "
          f"{(spent[key] - s0) / total * 1e3:.3f} ms per step")
