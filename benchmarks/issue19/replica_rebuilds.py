"""Per-replica rebuilds (issue 19): what each value of ``neighbors.REBUILD_ALONG`` costs
on a campaign batch, in one process, alternating.

For each value, a fresh simulation of every replica of the checkpoint (the checkpoint's
skin, eager steps with the C loops, seed 3: the same trajectory for every value up to
the rebuild times) runs STEPS steps in blocks of BLOCK, the values taking turns. It
prints per value the build events, the replica builds, the milliseconds spent
rebuilding (median block, scaled to the run) and per step. ALONG = 0 is the whole-batch
policy (every replica rebuilt whenever one needs it). A value ``A:M`` also sets
``neighbors.REBUILD_MOST`` to M (2: never; sixteenth session), else it keeps its default.

    python benchmarks/issue19/replica_rebuilds.py CKPT [THREADS] [STEPS] [BLOCK] [ALONG,..] [PE,..]

``PE,...`` gives each replica its own Pe (a batch whose replicas move at different
speeds, as a batched Pe sweep does).
"""

# ruff: noqa: E402  (threads are set before the imports that read them)

import dataclasses
import statistics
import sys
import time

import torch
import yaml

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 600
block = int(sys.argv[4]) if len(sys.argv) > 4 else 100
alongs = (sys.argv[5] if len(sys.argv) > 5 else "0,0.8,1").split(",")

from torchrings import neighbors

MOST = neighbors.REBUILD_MOST


def policy(a: str) -> None:
    """Set the rebuild policy of value ``a`` (``ALONG`` or ``ALONG:MOST``)."""
    along, _, most = a.partition(":")
    neighbors.REBUILD_ALONG = float(along)
    neighbors.REBUILD_MOST = float(most) if most else MOST

from torchrings.config import model_params
from torchrings.simulation import Simulation
from torchrings.state import RingState

ckpt = torch.load(sys.argv[1], weights_only=False)
cfg = yaml.safe_load(ckpt["config_yaml"])
params = model_params(cfg)
if len(sys.argv) > 6:  # a Pe per replica
    params = [dataclasses.replace(p, Pe=float(v))
              for p, v in zip(params, sys.argv[6].split(","), strict=True)]
state = RingState.from_state_dict(ckpt["sim"]["state"])
skin = float(ckpt["sim"]["neighbours"]["skin"])
sims, spent = {}, {}
for a in alongs:
    sim = Simulation(params, state, seed=3, skin=skin)
    spent[a] = []
    inner = sim.rebuild_neighbors

    def timed(at=None, replicas=None, inner=inner, a=a):
        t0 = time.perf_counter()
        inner(at=at, replicas=replicas)
        spent[a][-1] += time.perf_counter() - t0

    sim.rebuild_neighbors = timed
    sims[a] = sim
counts0 = {}
for r in range(steps // block):
    for a in (alongs if r % 2 == 0 else alongs[::-1]):
        sim = sims[a]
        policy(a)
        if r == 1:  # the first block builds from scratch: counted from here on
            counts0[a] = (sim.nlist.n_builds, sim.nlist.n_replica_builds)
        spent[a].append(0.0)
        sim.run(block)
B, P = state.n_systems, state.n_particles
pes = ",".join(f"{p.Pe:g}" for p in params)
print(f"{sys.argv[1]}: {B} replicas (Pe {pes}), {P} particles, skin {skin}, "
      f"{steps - block} steps "
      f"counted in blocks of {block}, {torch.get_num_threads()} thread(s)")
for a, sim in sims.items():
    events = sim.nlist.n_builds - counts0[a][0]
    builds = sim.nlist.n_replica_builds - counts0[a][1]
    blocks = spent[a][1:]
    ms = statistics.median(blocks) * len(blocks) * 1e3
    print(f"  ALONG {a}: {events} build events, {builds} replica builds "
          f"({builds / max(events, 1):.2f} per event, {builds / B:.1f} per replica), "
          f"rebuild {ms:.0f} ms ({ms / (steps - block):.3f} ms per step; blocks "
          f"{min(blocks) * 1e3:.0f}-{max(blocks) * 1e3:.0f} ms)")
