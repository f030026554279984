"""Variants of the compiled table build tried in the sixth session (not kept), timed in one
process against the build as it is, on replica 0 of a campaign checkpoint:

- ``span``: the count pass over one concatenated run per particle (the five runs of its
  stencil back to back, one int64 word of keep bits) instead of five padded runs;
- ``fused pops``: the ``K0`` pops of the main table in one compiled function (one kernel)
  instead of ``K0`` calls of one compiled pop;
- ``float div``: the stencil runs with the cell row found by a float64 division (and an
  exact integer correction) instead of an integer division.

    python benchmarks/issue19/build_variants.py CHECKPOINT [THREADS]

Each variant is checked equal to the build's own result before it is timed.
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch
import yaml

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
import torch._dynamo
from build_pieces import build_inputs, pops_fused

from torchrings import compile_options as co
from torchrings import neighbors as nb
from torchrings import step_table as st
from torchrings.config import model_params
from torchrings.simulation import Simulation
from torchrings.state import RingState

ckpt = torch.load(sys.argv[1], weights_only=False)
params = model_params(yaml.safe_load(ckpt["config_yaml"]))[0]
state = RingState.from_state_dict(ckpt["sim"]["state"]).replica(0)
sim = Simulation(params, state, seed=1, compile=True, skin=0.65)
sim.run(3)
b = build_inputs(sim, sim._step_capacity)
P, n, pts, sx, sy, start, length, L = b.P, b.n, b.pts, b.sx, b.sy, b.start, b.length, b.L
tagged, first, count, words, counts, K0, inverse = (b.tagged, b.first, b.count, b.words,
                                                    b.counts, b.K0, b.inverse)
cut2, same2 = b.cargs[-2:]


def span_count(sx, sy, tagged, first, start, length, n, cut2, same2, T):
    pre = torch.cumsum(length, 0, dtype=torch.int32)
    shift = start - (pre - length)
    t = torch.arange(T, dtype=torch.int32)[:, None]
    base = shift[st.ROWS - 1]
    for r in range(st.ROWS - 2, -1, -1):
        base = torch.where(t < pre[r], shift[r], base)
    valid = t < pre[st.ROWS - 1]
    cand = torch.where(valid, base + t, 0)
    dx, dy = sx[cand] - sx, sy[cand] - sy
    r2 = dx * dx + dy * dy
    j, i = tagged[cand] & st.TAG_MASK, tagged & st.TAG_MASK
    same = (j >= first) & (j < first + n)
    gap = (j - i).abs()
    me = cand == torch.arange(sx.shape[0], dtype=torch.int32)
    limit = torch.where(same, torch.where(me | (gap == 1) | (gap == n - 1), -1.0,
                                          min(same2, cut2)), cut2)
    w = ((valid & (r2 <= limit)).to(torch.int64) << t.to(torch.int64)).sum(0)
    per = st._popcount(w)
    return w, torch.zeros_like(per).index_put(((tagged & st.TAG_MASK).to(torch.int64),), per)


def runs_float_div(sorted_cell, shape, starts, ends):
    ncx = shape[0].to(torch.int32)
    q = torch.floor(sorted_cell.to(torch.float64) / ncx.to(torch.float64)).to(torch.int32)
    r = sorted_cell - q * ncx
    q = q - (r < 0).to(torch.int32) + (r >= ncx).to(torch.int32)
    # stencil_runs with scy = q (the rest as there)
    reach = nb.CELLS_PER_CUTOFF
    ncy = shape[1].to(torch.int32)
    scx = sorted_cell - q * ncx
    left, right = (scx - reach).clamp(min=0), torch.minimum(scx + reach, ncx - 1)
    dys = torch.arange(-reach, reach + 1, dtype=torch.int32)
    ry = q[None, :] + dys[:, None]
    inside = (ry >= 0) & (ry < ncy)
    ry = torch.minimum(ry.clamp(min=0), ncy - 1) * ncx
    st_ = starts[(left[None, :] + ry).to(torch.int64)]
    return st_, torch.where(inside, ends[(right[None, :] + ry).to(torch.int64)] - st_, 0)


def compiled(fn):
    return torch.compile(fn, dynamic=False, options=co.compile_options(None))


def T(f, k=10):
    f()
    t0 = time.perf_counter()
    for _ in range(k):
        f()
    return (time.perf_counter() - t0) / k * 1e3


span_T = 4 * -(-int(length.sum(0).max()) // 4)
span = compiled(span_count)
assert torch.equal(span(sx, sy, tagged, first, start, length, n, cut2, same2, span_T)[1],
                   counts)
t0 = time.perf_counter()
fused = compiled(pops_fused)
assert torch.equal(fused(words, start, first, inverse, tagged, n, K0),
                   st._main_rows(words, tagged, first, start, inverse, n, K0))
fused_compile = time.perf_counter() - t0
_, _, scid, shape, starts, ends = nb.cell_sort(pts, b.radius)
fdiv_c = compiled(runs_float_div)


def fdiv(a, b, c, d):
    torch._dynamo.mark_dynamic(c, 0)
    torch._dynamo.mark_dynamic(d, 0)
    return fdiv_c(a, b, c, d)


for got, want in zip(fdiv(scid, shape, starts, ends),
                     st._compiled_runs(scid, shape, starts, ends), strict=True):
    assert torch.equal(got, want)
print(f"{P} particles, {torch.get_num_threads()} thread(s); L = {L}, span = {span_T}, "
      f"K0 = {K0}; fused pops compiled in {fused_compile:.0f} s")
cargs = (sx, sy, tagged, first, start, length, n, cut2, same2)
pargs = (words, tagged, first, start, inverse, n, K0)
for r in range(3):
    print(f"round {r}: count pass {T(lambda: count(*cargs, L)):.1f} ms"
          f" / span {T(lambda: span(*cargs, span_T)):.1f} ms;"
          f" {K0} pops {T(lambda: st._main_rows(*pargs)):.1f}"
          f" / fused {T(lambda: fused(words, start, first, inverse, tagged, n, K0)):.1f} ms;"
          f" runs {T(lambda: st._compiled_runs(scid, shape, starts, ends)):.2f}"
          f" / float div {T(lambda: fdiv(scid, shape, starts, ends)):.2f} ms")
