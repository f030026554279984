"""Paper Fig. 2: gamma(t) for Lambda in {0.1, 1, 1.5, 10} and a snapshot of each final state.

Reads the jobs of ``python -m torchrings.run -m +experiment=fig2`` (default
``outputs/fig2``) and writes ``experiments/fig2/fig2.png`` (panel a: final snapshots,
panel b: gamma(t), replica mean and spread), ``fig2.csv`` (the curves) and
``fig2_summary.csv`` (final gamma per Lambda: mean over the last 10% of the run).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from torchrings import ModelParams, read_trajectory
from torchrings.analysis import fit_power_law, fit_power_law_replicas, replica_average
from torchrings.config import PHYSICS_KEYS
from torchrings.plotting import draw_positions
from torchrings.sweep import find_jobs

HERE = Path(__file__).parent / "fig2"


def per_replica(values: np.ndarray) -> np.ndarray:
    """Observable values as ``(replicas, times)``."""
    return values[None, :] if values.ndim == 1 else values.T


def collect(jobs: list) -> dict[float, tuple]:
    """Lambda -> (t, gamma (replicas, times), last snapshot of one replica, params).

    Jobs may hold one Lambda (``Lambda``) or one per replica (``replica_Lambda``);
    replicas of equal Lambda are pooled.
    """
    out: dict[float, tuple] = {}
    for job in jobs:
        cfg = job.config
        params = ModelParams(**{key: cfg[key] for key in PHYSICS_KEYS})
        traj = read_trajectory(job.path)
        g = traj.observables["gamma"]
        t, G = g["time"], per_replica(g["value"])
        lams = cfg.get("replica_Lambda") or [cfg["Lambda"]] * G.shape[0]
        for b, lam in enumerate(float(v) for v in lams):
            sel = traj.system == b
            snap = (traj.positions[-1][sel], traj.types[sel], float(traj.times[-1]))
            if lam in out and out[lam][0].size == t.size:
                out[lam] = (t, np.vstack([out[lam][1], G[b:b + 1]]), out[lam][2], params)
            elif lam not in out:
                out[lam] = (t, G[b:b + 1], snap, params)
    return out


def decay(t: np.ndarray, G: np.ndarray, t_min: float) -> dict[str, float]:
    """Power-law fit ``gamma/gamma_0 ~ t^a`` over ``t >= t_min`` (error bar from the
    replicas where there are several), for comparison with Fig. 4's exponent."""
    if t[-1] <= 10 * t_min:  # less than a decade: no fit
        return {"decay_exponent": float("nan"), "decay_exponent_err": float("nan"),
                "fit_t_min": t_min}
    if G.shape[0] > 1:
        p = fit_power_law_replicas(t, G, t_min=t_min, log_bins=20)
    else:
        p = fit_power_law(t, G[0], t_min=t_min, log_bins=20)
    return {"decay_exponent": p.exponent, "decay_exponent_err": p.exponent_err,
            "fit_t_min": t_min}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=Path("outputs/fig2"))
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--fit-t-min", type=float, default=50.0,
                    help="start of the power-law fit of gamma(t) (tau_R)")
    a = ap.parse_args()
    series = collect(find_jobs(a.runs))
    if not series:
        raise SystemExit(f"no jobs under {a.runs}")
    a.out.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(4.0 + 2.6 * len(series), 5.2))
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, len(series) + 2, height_ratios=[1, 0.08])
    ax_g = fig.add_subplot(grid[0, len(series):])
    rows, summary = {}, []
    for k, lam in enumerate(sorted(series, reverse=True)):
        t, G, (pos, types, t_snap), params = series[lam]
        avg = replica_average(G)
        ax_g.plot(t, avg.mean, label=f"$\\Lambda = {lam:g}$")
        if G.shape[0] > 1:
            ax_g.fill_between(t, avg.mean - avg.std, avg.mean + avg.std, alpha=0.25)
        rows[lam] = (t, avg.mean, avg.std)
        last = t >= 0.9 * t[-1]
        summary.append({"Lambda": lam, "t_final": float(t[-1]),
                        "gamma_final": float(np.nanmean(G[:, last])),
                        "gamma_final_spread": float(np.nanstd(G[:, last].mean(axis=1))),
                        "gamma_at_half": float(np.nanmean(G[:, np.abs(t - t[-1] / 2).argmin()])),
                        "replicas": G.shape[0], "N": params.N, **decay(t, G, a.fit_t_min)})
        ax = fig.add_subplot(grid[0, k])
        draw_positions(pos, types, params, ax=ax,
                       title=f"$\\Lambda = {lam:g}$, t = {t_snap:.0f}")
    ax_g.set_xlabel(r"$t/\tau_R$")
    ax_g.set_ylabel(r"$\gamma$")
    ax_g.set_ylim(0, 1)
    ax_g.legend(frameon=False)
    ax_g.set_title(f"N = {params.N}, Pe = {params.Pe:g}, f = {params.f:g}")
    fig.tight_layout()
    fig.savefig(a.out / "fig2.png", dpi=110)
    with open(a.out / "fig2.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        lams = sorted(rows)
        w.writerow(["t"] + [f"{s}_L{lam:g}" for lam in lams for s in ("gamma_mean", "gamma_std")])
        T = min(len(rows[lam][0]) for lam in lams)
        for i in range(T):
            w.writerow([f"{rows[lams[0]][0][i]:g}"] +
                       [f"{rows[lam][j][i]:.5f}" for lam in lams for j in (1, 2)])
    with open(a.out / "fig2_summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(sorted(summary, key=lambda r: r["Lambda"]))
    for r in sorted(summary, key=lambda r: r["Lambda"]):
        print(f"Lambda = {r['Lambda']:>5g}: gamma(t_final = {r['t_final']:.0f}) = "
              f"{r['gamma_final']:.3f} +- {r['gamma_final_spread']:.3f}; at t/2: "
              f"{r['gamma_at_half']:.3f}; gamma ~ t^({r['decay_exponent']:.3f} +- "
              f"{r['decay_exponent_err']:.3f}) for t >= {r['fit_t_min']:g}")


if __name__ == "__main__":
    main()
