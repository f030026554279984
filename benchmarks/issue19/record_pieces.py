"""The runner's record, piece by piece, on a settled state (issue 19, tenth session).

Replica 0 of a campaign checkpoint is stepped compiled for 200 steps, then each piece of
:func:`torchrings.run.measure` (the observables' ring-neighbour table, clusters, areas,
and the energies) is timed alone, the mean of 20 calls, beside 100 steps.

    python benchmarks/issue19/record_pieces.py CHECKPOINT [THREADS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import importlib
import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)
import yaml

from torchrings import config
from torchrings.run import measure
from torchrings.simulation import Simulation
from torchrings.state import RingState

obs = importlib.import_module("torchrings.observables")  # tr.observables is the function
ck = torch.load(sys.argv[1], weights_only=False)
params = config.model_params(yaml.safe_load(ck["config_yaml"]))[0]
state = RingState.from_state_dict(ck["sim"]["state"]).replica(0)
sim = Simulation(params, state, seed=3, skin=0.65, compile=True)
sim.run(200)
s = sim.state


def timed(name, fn, n=20):
    fn()
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        out = fn()
    print(f"{name:28s} {1e3 * (time.perf_counter() - t0) / n:7.2f} ms")
    return out


centres = timed("ring_centres", lambda: obs.ring_centres(s.positions))
cutoff = obs.neighbor_cutoff(params)
table = timed("ring_neighbor_table", lambda: obs.ring_neighbor_table(centres, cutoff))
timed("neighbor_type_counts", lambda: obs.neighbor_type_counts(table, s.types))
timed("connected_components", lambda: obs.connected_components(table, s.types == 1))
timed("areas+perims", lambda: (obs.ring_areas(s.positions), obs.ring_perimeters(s.positions)))
timed("observables_per_replica", lambda: obs.observables_per_replica(s, [params]))
timed("energy_terms", lambda: {k: float(v) for k, v in sim.energy_terms().items()})
timed("measure", lambda: measure(sim))
timed("check_health", lambda: sim.check_health())
timed("100 steps", lambda: sim.run(100), n=3)
