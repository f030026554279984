"""Rebuild policies replayed on one recorded trajectory (sixteenth session, issue 19).

The bench's 16 x 500 batch (``torchrings.bench.equilibrate``, then compiled float32 at
the default skin, 80 steps) runs STEPS steps while every position is kept (0.64 MB a
step). Then each policy is replayed on the recording: before each step, each replica's
largest displacement from its list positions; when one passes skin/2 the policy names
the replicas to rebuild, which take that step's positions as their list positions. A
build of k replicas is priced from COST (ms, measured by ``partial_sizes.py`` after this
session's change; the whole batch costs WHOLE). Prints per policy the build events,
replica builds and the priced rebuild time. Live costs differ (partial builds cost more
between steps than back to back): the replay ranks policies, ``pair_policies.py``
measures them.

    python benchmarks/issue19/policy_replay.py [STEPS] [THREADS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import tempfile
from pathlib import Path

import torch

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 3000
torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)

from torchrings import bench
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, Simulation
from torchrings.state import RingState

COST = {1: 2.12, 2: 2.71, 4: 3.57, 6: 4.64, 8: 5.64, 10: 6.55, 12: 7.26, 14: 8.10, 15: 8.81}
WHOLE = 7.58
B = 16

with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "eq.pt"
    bench.equilibrate(500, B, 1000, 0, None, path)
    state = RingState.from_state_dict(torch.load(path, weights_only=True))
sim = Simulation(ModelParams(N=500, **bench.BENCH_MODEL), state, seed=1, skin=DEFAULT_SKIN,
                 compile=True)
sim.run(80)
xs = torch.empty((steps + 1, *sim.state.positions.shape), dtype=torch.float32)
xs[0] = sim.state.positions
for t in range(steps):
    sim.step()
    xs[t + 1] = sim.state.positions
xs = xs.view(steps + 1, B, -1, 2)
half = 0.5 * sim.nlist.skin


def cost(k: int) -> float:
    """The priced build of k replicas (linear between the measured sizes)."""
    if k == B:
        return WHOLE
    lo = max(s for s in COST if s <= k)
    hi = min((s for s in COST if s >= k), default=lo)
    return COST[lo] if hi == lo else COST[lo] + (COST[hi] - COST[lo]) * (k - lo) / (hi - lo)


def replay(along: float, most: float, most_along: float) -> tuple[int, int, float]:
    ref, events, builds, spent = xs[0].clone(), 0, 0, 0.0
    for t in range(1, steps + 1):
        d = (xs[t] - ref).pow(2).sum(-1).amax(1).sqrt().tolist()
        if max(d) <= half:
            continue
        due = [b for b, r in enumerate(d) if r > along * half]
        if len(due) >= most * B:
            due = [b for b, r in enumerate(d) if r > min(most_along, along) * half]
        events, builds, spent = events + 1, builds + len(due), spent + cost(len(due))
        for b in due:
            ref[b] = xs[t, b]
    return events, builds, spent


print(f"16 x 500 rings, {steps} steps recorded, skin {sim.nlist.skin}")
for name, policy in (("whole batch (ALONG 0)", (0.0, 2.0, 0.0)),
                     ("ALONG 0.5 alone (before)", (0.5, 2.0, 0.0)),
                     ("ALONG 0.6 alone", (0.6, 2.0, 0.0)),
                     ("ALONG 0.6, MOST 5/8 past 0.2 (default)", (0.6, 0.625, 0.2)),
                     ("ALONG 0.7, MOST 1/2 past 0.2", (0.7, 0.5, 0.2))):
    e, b, ms = replay(*policy)
    print(f"  {name:40s}: {e} build events, {b} replica builds, priced {ms:.0f} ms "
          f"({ms / steps:.3f} ms a step)")
