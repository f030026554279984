"""The build's passes at a given size (issue 19, seventh session): the main table's ``K0``
pops (one compiled pop per row, as ``step_table._main_rows`` does) against the same pops
fused into one compiled function, and the count pass; on the initial state of N rings
after a few eager steps. Min of 5 calls, 3 alternating rounds, one process. The inputs
(``build_pieces.build_inputs``) and the fused pops (``build_pieces.pops_fused``) are
those of ``build_variants.py``, which takes a checkpoint instead.

    python benchmarks/issue19/pops_at_size.py N [THREADS] [STEPS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
from build_pieces import best_ms, build_inputs, pops_fused

import torchrings as tr
from torchrings import compile_options as co
from torchrings import step_table as st

N = int(sys.argv[1])
params = tr.ModelParams(N=N, Pe=0.4, Lambda=10.0)
sim = tr.Simulation(params, tr.init_state(params, seed=0, dtype=torch.float32), seed=1,
                    skin=1.0)
sim.run(int(sys.argv[3]) if len(sys.argv) > 3 else 20)
b = build_inputs(sim, None)
P, L, n, K0, count, cargs = b.P, b.L, b.n, b.K0, b.count, (*b.cargs, b.L)
words, start, first, inverse, tagged = b.words, b.start, b.first, b.inverse, b.tagged

t0 = time.perf_counter()
fused = torch.compile(pops_fused, dynamic=False, options=co.compile_options(None))
fargs = (words, start, first, inverse, tagged, n, K0)
assert torch.equal(fused(*fargs), st._main_rows(words, tagged, first, start, inverse, n, K0))
print(f"{P} particles, L = {L}, words {words.dtype}, K0 = {K0}; fused compiled in "
      f"{time.perf_counter() - t0:.0f} s", flush=True)


for r in range(3):
    a = best_ms(lambda: st._main_rows(words, tagged, first, start, inverse, n, K0), 5)
    b = best_ms(lambda: fused(*fargs), 5)
    c = best_ms(lambda: count(*cargs), 5)
    print(f"round {r}: {K0} pops {a:.1f} ms, fused {b:.1f} ms; count pass {c:.1f} ms",
          flush=True)
