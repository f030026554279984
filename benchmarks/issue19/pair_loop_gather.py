"""The pair loop of the compiled step alone (as in ``kernels.pair_block``), 9 x 10^5
synthetic slots, with its gathers as ``index_select`` against
``torchrings.neighbors.take`` (``torch.gather``); min and median of 30 calls, 4
alternating rounds, 1 thread.

    python benchmarks/issue19/pair_loop_gather.py [VECTOR_BITS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys

import torch

torch.set_num_threads(1)
from build_pieces import call_times

import torchrings as tr
from torchrings import compile_options as co
from torchrings import kernels as kn
from torchrings.neighbors import take
from torchrings.step_table import unpack_slots

P, K = 100000, 9
gen = torch.Generator().manual_seed(0)
xs = torch.rand(P + 1, generator=gen) * 300
ys = torch.rand(P + 1, generator=gen) * 300
near = torch.randint(-1500, 1500, (K, P), generator=gen)  # neighbours near in index
idx = (torch.arange(P)[None, :] + near).clamp(0, P - 1).to(torch.int32)
pk = idx | (torch.randint(0, 3, (K, P), generator=gen, dtype=torch.int32) << 29)
params = tr.ModelParams(N=100)
k = kn.step_constants(tr.Simulation(params, tr.init_state(params, seed=1), seed=1).coeffs)
bits = int(sys.argv[1]) if len(sys.argv) > 1 else None


def index_select(src, i):
    return src.index_select(0, i.reshape(-1)).view(i.shape)


def make(gather):
    def pairs(xs, ys, pk):
        idx, other, type1 = unpack_slots(pk)
        gx = gather(xs, idx) - xs[:P]
        gy = gather(ys, idx) - ys[:P]
        r2 = gx * gx + gy * gy
        w = torch.where(r2 <= k.sigma2, k.eps_c,
                        (other & (r2 <= k.l_adh2)).to(xs.dtype) * k.eps_adh)
        coef = w * (torch.rsqrt(r2.clamp(min=1e-30)) - k.inv_sigma)
        cont = (other & (r2 <= k.l_Lambda2)).to(xs.dtype)
        return ((coef * gx).sum(0), (coef * gy).sum(0),
                torch.where(type1, cont, 0.0).sum(0), cont.sum(0))

    return torch.compile(pairs, dynamic=False, options=co.compile_options(bits))


a, b = make(index_select), make(take)
assert all(torch.equal(u, v) for u, v in zip(a(xs, ys, pk), b(xs, ys, pk), strict=True))


def timed(f, calls=30):
    ts = call_times(f, calls)
    return f"{ts[0] * 1e3:.2f} / {ts[calls // 2] * 1e3:.2f} ms"


print(f"{K} x {P} slots, vector bits {bits}; min / median")
for r in range(4):
    print(f"round {r}: index_select {timed(lambda: a(xs, ys, pk))}, "
          f"take {timed(lambda: b(xs, ys, pk))}")
