"""The noise drawn step by step (``native.normals`` each step, as before the sixteenth
session) against drawn ahead (``torchrings.noise.RingNoise``), in one process,
alternating rounds of NOISE_STEPS draws, float32, for the bench's 16 x 500 and 8000
rings (and 10^4). Checks that both give the same numbers first.

    python benchmarks/issue19/noise_ahead_ab.py [THREADS] [ROUNDS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 400

from torchrings import native, noise

native.load()
cpu, f32 = torch.device("cpu"), torch.float32
K = noise.NOISE_STEPS
for B, n in ((16, 500), (1, 8000), (1, 10000)):
    gens = [[torch.Generator().manual_seed(b) for b in range(B)] for _ in range(2)]
    ahead = noise.RingNoise(gens[1], n)
    for _ in range(K + 3):
        assert torch.equal(native.normals(gens[0], n, f32), ahead.draw(cpu, f32))
    spent = {"step by step": [], "ahead": []}
    for r in range(rounds):
        order = list(spent) if r % 2 == 0 else list(spent)[::-1]
        for name in order:
            t0 = time.perf_counter()
            for _ in range(K):
                if name == "ahead":
                    ahead.draw(cpu, f32)
                else:
                    native.normals(gens[0], n, f32)
            spent[name].append((time.perf_counter() - t0) / K)
    med = {k: sorted(v)[len(v) // 2] * 1e6 for k, v in spent.items()}
    print(f"{B:2d} x {n:5d} rings: " + ", ".join(f"{k} {v:.1f} us" for k, v in med.items())
          + " a step (medians)")
