"""Time each part of the compiled step table's rebuild, and the step function, at N rings.

    python benchmarks/issue19/profile_rebuild.py 10000 2   # N, threads
    python benchmarks/issue19/profile_rebuild.py CHECKPOINT.pt 1   # a campaign state

With a checkpoint, replica 0 of its state (settled) is profiled, at skin 0.65.

The equilibrated state (200 eager steps from ``mixed``) is cached in the temp directory
and shared with ``ab_before_after.py``.
"""

# ruff: noqa: E402  (threads are set and sys.path prepared before the imports)

import sys
import tempfile
import time
from pathlib import Path

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)
ARG = sys.argv[1] if len(sys.argv) > 1 else "10000"
from torchrings import neighbors as nb
from torchrings import step_table as st
from torchrings.params import ModelParams
from torchrings.simulation import Simulation
from torchrings.state import RingState, init_state

if ARG.endswith(".pt"):
    import yaml

    from torchrings.config import model_params

    ckpt = torch.load(ARG, weights_only=False)
    params = model_params(yaml.safe_load(ckpt["config_yaml"]))[0]
    state = RingState.from_state_dict(ckpt["sim"]["state"]).replica(0)
    sim = Simulation(params, state, seed=1, compile=True, skin=0.65)
else:
    N = int(ARG)
    p = Path(tempfile.gettempdir()) / f"torchrings_eq_{N}.pt"
    params = ModelParams(N=N, Pe=0.4, Lambda=10.0)
    if not p.exists():
        s = init_state(params, mode="mixed", seed=0, dtype=torch.float32)
        sim = Simulation(params, s, seed=0)
        sim.run(200)
        torch.save(sim.state.state_dict(), p)
    state = RingState.from_state_dict(torch.load(p, weights_only=True))
    sim = Simulation(params, state, seed=1, compile=True)
sim.run(3)
x = sim.state.positions
s = sim.state
nl = sim.nlist
from torchrings.simulation import same_ring_range

same_ring = same_ring_range(params) + nl.skin


def T(f, k=10):
    f()
    t0 = time.perf_counter()
    for _ in range(k):
        r = f()
    return (time.perf_counter() - t0) / k * 1e3, r


ms, _ = T(
    lambda: st.compiled_step_pairs(
        x,
        s.system,
        s.n_systems,
        s.types,
        nl.radius,
        same_ring,
        sim._step_capacity,
    )
)
print(f"compiled_step_pairs total {ms:.2f} ms")
P = x.shape[0] * x.shape[1]
pts = x.detach().reshape(P, 2)
ms, r = T(lambda: nb.cell_sort(pts, nl.radius))
print(f"cell_sort {ms:.2f}")
order, sp, scid, shape, starts, ends = r
cell = nl.radius / nb.CELLS_PER_CUTOFF
lo = pts.min(0).values
cid = torch.floor((pts - lo) / cell).to(torch.int32)
cid = cid[:, 0] + int(shape[0]) * cid[:, 1]
ms, _ = T(lambda: torch.sort(cid, stable=True))
print(f"  sort {ms:.2f}")
ms, _ = T(lambda: torch.bincount(cid, minlength=int(shape[0] * shape[1])))
print(f"  bincount {ms:.2f}  cells {int(shape[0] * shape[1])}")
ms, _ = T(lambda: pts.index_select(0, order))
print(f"  index_select {ms:.2f}")
ms, r = T(lambda: st._compiled_runs(scid, shape, starts, ends))
print(f"runs {ms:.2f}")
start, length = r
order32, sx, sy = order.to(torch.int32), sp[:, 0].contiguous(), sp[:, 1].contiguous()
start, length = start.contiguous(), length.to(torch.int32).contiguous()
ms, L = T(lambda: st.run_length(length))
print(f"run_length {ms:.2f} L={L} mean run {length.float().mean():.2f} max {int(length.max())}")
n = s.n_per_ring
ring_s = nb.ring_of(P, n, x.device).index_select(0, order32)
tagged = order32 | ((s.types == 1).index_select(0, ring_s).to(torch.int32) << st.TAG_BIT)
first = ring_s * n
cut2, same2 = nl.radius**2, same_ring**2
cp = st._compiled("count", st._count_pass)
ms, r = T(lambda: cp(sx, sy, tagged, first, start, length, n, cut2, same2, L))
print(f"count pass {ms:.2f}")
words, counts = r
ms, cap = T(lambda: st.choose_capacity(counts, sim._step_capacity))
print(f"choose_capacity {ms:.2f} {cap}")
K0 = cap[0]
inverse = torch.empty_like(order32).index_put_(
    (order32.to(torch.int64),), torch.arange(P, dtype=torch.int32)
)
fill = st._compiled("fill", st._fill_pass)
ar = torch.arange(P, dtype=torch.int32)
ms, _ = T(lambda: fill(words, tagged, first, start, inverse, ar,
                       torch.arange(K0, dtype=words.dtype), n))
print(f"fill main (the binary-lifting pass, not used for the main table) {ms:.2f}")
ms, _ = T(lambda: st._main_rows(words, tagged, first, start, inverse, n, K0))
print(f"main rows ({K0} pops) {ms:.2f}")
ms, _ = T(lambda: torch.empty_like(order32).index_put_(
    (order32.to(torch.int64),), torch.arange(P, dtype=torch.int32)))
print(f"inverse {ms:.2f}")
for level, (s0, K, Q) in enumerate(st.level_shapes(cap)):
    rows, _ = st.overflow_columns(counts, s0, Q)
    ranks = torch.arange(s0, s0 + K, dtype=words.dtype)
    ms, _ = T(lambda r=rows, k=ranks: fill(words, tagged, first, start, inverse,
                                            r.to(torch.int32), k, n))
    print(f"fill level {level + 1} {ms:.2f}")
s0, _, Q = st.level_shapes(cap)[0]
ms, _ = T(lambda: st.overflow_columns(counts, s0, Q))
print(f"overflow_columns {ms:.2f}")
ms, _ = T(lambda: nl.mark_built(x, s.system, s.n_systems))
print(f"mark_built {ms:.2f}")
ms, _ = T(lambda: sim.rebuild_neighbors())
print(f"sim.rebuild_neighbors {ms:.2f}")
spp = sim.step_pairs.tensors()
ms, _ = T(
    lambda: sim._step_fn(
        s.positions,
        s.theta,
        sim._noise(),
        nl.reference,
        spp,
        sim._lam_rows,
        sim._v0,
        sim._noise_r,
        sim._k,
    ),
    20,
)
print(f"step fn {ms:.2f}")
print(
    "mean neighbours",
    float((counts).float().mean()),
    "cands/particle",
    float(length.float().sum(0).mean()),
    "padded",
    5 * L,
)
