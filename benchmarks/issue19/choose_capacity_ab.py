"""choose_capacity before (a commit's package, imported as ``torchrings_before``: the
loop over every layout) against this tree (``best_layout``, every cost at once), in one
process, alternating, best of 4 rounds of 50 calls, 2 threads (fourteenth session,
issue 19). Counts of 10^5 particles: a settled N = 10^4 campaign state's histogram
(most neighbours 19) and Poisson counts with and without a crowded tail.

    mkdir -p /tmp/abpkg && cp -r BEFORE/torchrings /tmp/abpkg/torchrings_before
    python benchmarks/issue19/choose_capacity_ab.py
"""

# ruff: noqa: E402  (sys.path is prepared before the import of the old package)

import sys
import time

import torch

sys.path.insert(0, "/tmp/abpkg")
import torchrings_before.step_table as before

from torchrings import step_table as after

torch.set_num_threads(2)
g = torch.Generator().manual_seed(0)
hist = [85, 66, 302, 1108, 3765, 8191, 15214, 22077, 17474, 13602, 7922, 4168, 2747, 1792,
        916, 403, 108, 42, 13, 5]
cases = {"campaign N = 10^4": torch.repeat_interleave(torch.arange(len(hist)),
                                                      torch.tensor(hist))}
for lam, tail in ((12.0, 0), (12.0, 45), (25.0, 0)):
    c = torch.poisson(torch.full((100000,), lam), generator=g).to(torch.int64)
    c[:20] += tail
    cases[f"Poisson {lam:g}, 20 particles +{tail}"] = c
for name, c in cases.items():
    res: dict[str, list[float]] = {}
    caps = {}
    for _ in range(4):
        for k, m in (("before", before), ("after", after)):
            m.choose_capacity(c, None)
            t0 = time.perf_counter()
            for _call in range(50):
                caps[k] = m.choose_capacity(c, None)
            res.setdefault(k, []).append((time.perf_counter() - t0) / 50 * 1e3)
    assert caps["before"] == caps["after"]
    print(f"{name} (most neighbours {int(c.max())}): "
          + ", ".join(f"{k} {min(v):.3f} ms" for k, v in res.items())
          + f"; capacity {caps['after']} (equal)")
