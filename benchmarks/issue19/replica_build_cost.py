"""Per-replica rebuilds, priced with today's build (eleventh session, issue 19).

On a campaign checkpoint of B replicas, times the C build of the whole batch (replicas
tiled on one grid, as the step rebuilds now) against B builds of one replica each (what
per-replica rebuilds would run if every replica rebuilt), median and best of 7, in
alternating blocks; and ``choose_capacity`` on the batch's counts, which a partial
rebuild would still pay on the whole table.

    python benchmarks/issue19/replica_build_cost.py CHECKPOINT THREADS
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch
import yaml

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
from torchrings import native
from torchrings import step_table as st
from torchrings.config import model_params
from torchrings.simulation import same_ring_range
from torchrings.state import RingState

assert native.load()
ckpt = torch.load(sys.argv[1], weights_only=False)
params = model_params(yaml.safe_load(ckpt["config_yaml"]))[0]
sd = ckpt["sim"]
state = RingState.from_state_dict(sd["state"])
listed = sd.get("list_positions")
x = (state.positions if listed is None else listed).to(state.dtype)
B = state.n_systems
R, n, _ = x.shape
Nb = R // B
skin = float(sd["neighbours"]["skin"])
radius = params.cutoff + skin
same = same_ring_range(params) + skin


def batched() -> st.StepPairs:
    return st.compiled_step_pairs(x, state.system, B, state.types, radius, same, None,
                                  4.0 * radius, compile_runs=False)


def per_replica() -> list[st.StepPairs]:
    zero = torch.zeros(Nb, dtype=state.system.dtype)
    return [st.compiled_step_pairs(x[b * Nb:(b + 1) * Nb], zero, 1,
                                   state.types[b * Nb:(b + 1) * Nb], radius, same, None,
                                   4.0 * radius, compile_runs=False) for b in range(B)]


def timed(fn, k: int = 7) -> tuple[float, float]:
    fn()
    times = []
    for _ in range(k):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[k // 2] * 1e3, times[0] * 1e3


table = batched()
counts = torch.bincount((table.main & st.INDEX_MASK).flatten(), minlength=R * n + 1)[:R * n]
print(f"{sys.argv[1]}: B = {B} x {Nb} rings of {n}, skin {skin}, capacity {table.capacity}")
for name, fn in (("batched", batched), ("per-replica", per_replica)) * 2:
    med, best = timed(fn)
    print(f"  {name:12s} median {med:7.2f} ms  best {best:7.2f} ms")
med, _ = timed(lambda: st.choose_capacity(counts, table.capacity))
print(f"  choose_capacity on the batch's {R * n} counts: {med:.2f} ms")
