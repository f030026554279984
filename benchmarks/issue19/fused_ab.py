"""The C step's two forms on the same inputs (issue 19, fifteenth session): the pair sums
then the ring step (two calls, the sums through memory) against the fused step (one
pass), the pair sums alone, and the ring step through its custom op, called directly,
and through ctypes alone (the op's wrapper cost); replica 0 of a campaign checkpoint,
best of 8 x 50 calls each, alternating.

    python benchmarks/issue19/fused_ab.py CHECKPOINT [THREADS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import ctypes
import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)

import yaml

from torchrings import native
from torchrings.config import model_params
from torchrings.kernels import native_constants, native_table_sums, padded_planes, ring_constants
from torchrings.simulation import Simulation
from torchrings.state import RingState

ckpt = torch.load(sys.argv[1], weights_only=False)
params = model_params(yaml.safe_load(ckpt["config_yaml"]))[0]
sim = Simulation(params, RingState.from_state_dict(ckpt["sim"]["state"]).replica(0), seed=3,
                 compile=True)
sim.run(50)
s, k = sim.state, sim._k
sp = sim.step_pairs.tensors()
R, n, _ = s.positions.shape
c = [*ring_constants(k), k.dt, k.mu]
ring_args = (s.theta, sim._v0, sim.nlist.reference, 1, c)
xb, yb = padded_planes(s.positions)
sums = native_table_sums(xb, yb, sp, n, k)
raw_c = native._array(ctypes.c_float, c)


def split():
    xb, yb = padded_planes(s.positions)
    return native.ring_step(xb, yb, native_table_sums(xb, yb, sp, n, k), sim._lam_rows,
                            *ring_args)


def fused():
    return native.step_fused_eager(s.positions, sp[0], list(sp[1::3]), list(sp[2::3]),
                                   list(sp[3::3]), native_constants(k), sim._lam_rows,
                                   *ring_args)


def ring_raw():  # the C alone, fresh outputs as the op makes them
    x_new, d2 = torch.empty(R, n, 2), torch.empty(1)
    scratch = torch.empty(3 * R + torch.get_num_threads())
    native._lib.ring_step(xb.data_ptr() + 4 * n, yb.data_ptr() + 4 * n, sums.data_ptr(),
                          sim._lam_rows.data_ptr(), s.theta.data_ptr(), sim._v0.data_ptr(),
                          sim.nlist.reference.data_ptr(), R, n, 1, raw_c,
                          torch.get_num_threads(), scratch.data_ptr(), x_new.data_ptr(),
                          d2.data_ptr())


forms = {"split": split, "fused": fused,
         "pair sums only": lambda: native_table_sums(xb, yb, sp, n, k),
         "ring step (op)": lambda: native.ring_step(xb, yb, sums, sim._lam_rows, *ring_args),
         "ring step (ctypes)": ring_raw}
a, b = split(), fused()
print("split and fused equal:", torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]))
best = {}
for _ in range(8):
    for name, f in forms.items():
        t0 = time.perf_counter()
        for _ in range(50):
            f()
        best[name] = min(best.get(name, 1e9), (time.perf_counter() - t0) / 50)
for name, t in best.items():
    print(f"  {name:20s} {t * 1e3:.3f} ms")
