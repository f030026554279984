"""Calibration sweep of eps_P and Lambda_bar (MODEL.md, "Calibrating eps_P and Lambda_bar").

Runs every (Lambda_bar, Lambda) pair of one eps_P as batched replicas of one
Simulation (replicas may differ in Lambda and Lambda_bar), records gamma every
``--log-every`` tau_R, and writes ``<out>.csv`` (time series) and ``<out>.json``
(gamma averaged over the last 20% of the run, per pair). Resumable: the
simulation's state_dict is saved to ``<out>.pt`` every ``--checkpoint-every`` tau_R
and picked up when the same command is run again.

Example (the table in experiments/README.md):
    python experiments/calibrate.py --eps-P 10 --lambda-bar 0.1 0.3 1.0 \
        --lambdas 0.1 1 1.5 10 --N 300 --t-max 300 --out experiments/calibration/epsP10
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import torchrings as tr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--eps-P", type=float, default=10.0)
    ap.add_argument("--lambda-bar", type=float, nargs="+", default=[0.1, 0.3, 1.0])
    ap.add_argument("--lambdas", type=float, nargs="+", default=[0.1, 1.0, 1.5, 10.0])
    ap.add_argument("--N", type=int, default=300)
    ap.add_argument("--Pe", type=float, default=0.4)
    ap.add_argument("--init", default="mixed", choices=["mixed", "segregated"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--t-max", type=float, default=300.0)
    ap.add_argument("--log-every", type=float, default=1.0)
    ap.add_argument("--checkpoint-every", type=float, default=25.0)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)

    pairs = [(lb, lam) for lb in a.lambda_bar for lam in a.lambdas]
    base = tr.ModelParams(N=a.N, Pe=a.Pe, eps_P=a.eps_P)
    plist = [base.replace(Lambda_bar=lb, Lambda=lam) for lb, lam in pairs]
    B = len(plist)
    state = tr.init_state(base, mode=a.init, seed=a.seed, dtype=a.dtype, replicas=B)
    sim = tr.Simulation(plist, state, seed=a.seed)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    ckpt, series = a.out.with_suffix(".pt"), []
    if ckpt.exists():
        saved = torch.load(ckpt, weights_only=True)
        sim.load_state_dict(saved["sim"])
        series = [list(r) for r in saved["series"]]
        print(f"resumed at t = {sim.time:.1f}")
    dt = base.dt
    total = int(round(a.t_max / dt))
    log_k, ck_k = int(round(a.log_every / dt)), int(round(a.checkpoint_every / dt))
    t0 = time.perf_counter()
    if not series:
        series.append([0.0, *tr.observables_per_replica(sim.state, plist)["gamma"].tolist()])
    while sim.state.step < total:
        sim.step()
        step = sim.state.step
        if step % log_k == 0:
            g = tr.observables_per_replica(sim.state, plist)["gamma"].tolist()
            series.append([step * dt, *g])
        if step % ck_k == 0 or step == total:
            torch.save({"sim": sim.state_dict(), "series": torch.tensor(series)}, ckpt)
            rate = (step) / (time.perf_counter() - t0 + 1e-9)
            print(f"t = {step * dt:.0f}/{a.t_max:.0f} gamma = "
                  f"{np.round(series[-1][1:], 2).tolist()} ({rate:.0f} steps/s)", flush=True)
    arr = np.asarray(series)
    header = "t," + ",".join(f"Lbar{lb:g}_L{lam:g}" for lb, lam in pairs)
    np.savetxt(a.out.with_suffix(".csv"), arr, delimiter=",", header=header, comments="")
    tail = arr[arr[:, 0] >= 0.8 * arr[-1, 0]]
    summary = {"eps_P": a.eps_P, "N": a.N, "Pe": a.Pe, "init": a.init, "t_max": a.t_max,
               "seed": a.seed, "results": [
                   {"Lambda_bar": lb, "Lambda_bar/eps_P": lb / a.eps_P, "Lambda": lam,
                    "gamma_last20": float(np.nanmean(tail[:, 1 + k])),
                    "gamma_final": float(arr[-1, 1 + k])}
                   for k, (lb, lam) in enumerate(pairs)]}
    a.out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    for r in summary["results"]:
        print(f"Lambda_bar/eps_P = {r['Lambda_bar/eps_P']:.3f} Lambda = {r['Lambda']:>5}: "
              f"gamma(last 20%) = {r['gamma_last20']:.3f}")


if __name__ == "__main__":
    main()
