"""The build's passes at a given size (issue 19, seventh session): the main table's ``K0``
pops (one compiled pop per row, as ``step_table._main_rows`` does) against the same pops
fused into one compiled function, and the count pass; on the initial state of N rings
after a few eager steps. Min of 5 calls, 3 alternating rounds, one process. The setup
mirrors ``build_variants.py``, which takes a checkpoint instead; the fused pops are
``build_pieces.pops_fused``.

    python benchmarks/issue19/pops_at_size.py N [THREADS] [STEPS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
from build_pieces import call_times, pops_fused

import torchrings as tr
from torchrings import compile_options as co
from torchrings import neighbors as nb
from torchrings import step_table as st
from torchrings.simulation import same_ring_range

N = int(sys.argv[1])
params = tr.ModelParams(N=N, Pe=0.4, Lambda=10.0)
sim = tr.Simulation(params, tr.init_state(params, seed=0, dtype=torch.float32), seed=1,
                    skin=1.0)
sim.run(int(sys.argv[3]) if len(sys.argv) > 3 else 20)
x, s, nl = sim.state.positions, sim.state, sim.nlist
P, n = x.shape[0] * x.shape[1], s.n_per_ring
cut2, same2 = nl.radius**2, (same_ring_range(params) + nl.skin) ** 2
order, sx, sy, start, length = nb.cell_runs(x.detach().reshape(P, 2), nl.radius,
                                            st._compiled_runs)
L = st.run_length(length)
ring_s = nb.ring_of(P, n, x.device).index_select(0, order)
tagged = order | ((s.types == 1).index_select(0, ring_s).to(torch.int32) << st.TAG_BIT)
first = ring_s * n
count = st._compiled("count", st._count_pass)
cargs = (sx, sy, tagged, first, start, length, n, cut2, same2, L)
words, counts = count(*cargs)
K0 = st.choose_capacity(counts, None)[0]
inverse = torch.empty_like(order).index_put_((order.to(torch.int64),),
                                             torch.arange(P, dtype=torch.int32))


t0 = time.perf_counter()
fused = torch.compile(pops_fused, dynamic=False, options=co.compile_options(None))
fargs = (words, start, first, inverse, tagged, n, K0)
assert torch.equal(fused(*fargs), st._main_rows(words, tagged, first, start, inverse, n, K0))
print(f"{P} particles, L = {L}, words {words.dtype}, K0 = {K0}; fused compiled in "
      f"{time.perf_counter() - t0:.0f} s", flush=True)


def best_ms(f, calls=5):
    return call_times(f, calls)[0] * 1e3


for r in range(3):
    a = best_ms(lambda: st._main_rows(words, tagged, first, start, inverse, n, K0))
    b = best_ms(lambda: fused(*fargs))
    c = best_ms(lambda: count(*cargs))
    print(f"round {r}: {K0} pops {a:.1f} ms, fused {b:.1f} ms; count pass {c:.1f} ms",
          flush=True)
