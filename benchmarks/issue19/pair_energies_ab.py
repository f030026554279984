"""The records' pair energies (issue 19, fifteenth session): the C sums
(``native.table_pair_energies``) against the compiled torch ones
(``kernels.table_pair_energies`` with the C off), and the whole ``Simulation.energy_terms``,
on replica 0 of a campaign checkpoint, in one process; best of 10 calls each.

    python benchmarks/issue19/pair_energies_ab.py CHECKPOINT [THREADS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)

import yaml

from torchrings import native
from torchrings.config import model_params
from torchrings.kernels import table_pair_energies
from torchrings.simulation import Simulation
from torchrings.state import RingState


def best_ms(f, calls: int = 10) -> float:
    f()
    out = 1e9
    for _ in range(calls):
        t0 = time.perf_counter()
        f()
        out = min(out, time.perf_counter() - t0)
    return out * 1e3


ckpt = torch.load(sys.argv[1], weights_only=False)
params = model_params(yaml.safe_load(ckpt["config_yaml"]))[0]
state = RingState.from_state_dict(ckpt["sim"]["state"]).replica(0)
sim = Simulation(params, state, seed=3, compile=True)
sim.run(20)
table, x, c = sim.step_pairs.tensors(), sim.state.positions, sim.coeffs
c_form = torch.compile(table_pair_energies, dynamic=False)
print(f"energy_terms: {best_ms(sim.energy_terms):.2f} ms")
print(f"table_pair_energies, C: {best_ms(lambda: c_form(x, table, c)):.2f} ms")
with native.disabled():
    torch_form = torch.compile(table_pair_energies, dynamic=False)
    print(f"table_pair_energies, torch compiled: "
          f"{best_ms(lambda: torch_form(x, table, c)):.2f} ms")
