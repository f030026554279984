"""Paper Fig. 4: coarsening at Lambda = 10: gamma(t)/gamma_0 and M(t)/M_0 on log-log axes
with fitted power laws, and gamma vs M.

Reads the jobs of ``+experiment=fig4`` (three Pe) and ``+experiment=fig4_ratio`` (three
type ratios) under ``outputs/fig4``. The exponents are least-squares fits of
log(y/y0) vs log t over ``[--t-min, --t-max]`` (log-binned); their error bars come from
the spread over replicas where there are several, else from the fit. Writes
``experiments/fig4/fig4.png`` and ``fig4.csv``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from torchrings import read_trajectory
from torchrings.analysis import fit_power_law, fit_power_law_replicas, replica_average
from torchrings.sweep import find_jobs

HERE = Path(__file__).parent / "fig4"


def fit(t: np.ndarray, Y: np.ndarray, t_min: float, t_max: float):
    if Y.shape[0] > 1:
        return fit_power_law_replicas(t, Y, t_min=t_min, t_max=t_max, log_bins=20)
    return fit_power_law(t, Y[0], t_min=t_min, t_max=t_max, log_bins=20)


def curves(jobs: list) -> list[tuple]:
    """``(job, Pe, replica indices)`` per curve: one per job, or one per distinct Pe of a
    job whose replicas differ in Pe (``replica_Pe``)."""
    out = []
    for job in jobs:
        cfg = job.config
        pes = cfg.get("replica_Pe") or [cfg["Pe"]] * int(cfg.get("replicas") or 1)
        for pe in sorted({float(v) for v in pes}):
            out.append((job, pe, [b for b, v in enumerate(pes) if float(v) == pe]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, nargs="+", default=[Path("outputs/fig4")],
                    help="output folders of the sweeps (several allowed)")
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--t-min", type=float, default=10.0)
    ap.add_argument("--t-max", type=float, default=None)
    a = ap.parse_args()
    jobs = [job for runs in a.runs for job in find_jobs(runs)]
    if not jobs:
        raise SystemExit(f"no jobs under {' '.join(map(str, a.runs))}")
    a.out.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(14, 9))
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 3)
    rows = []
    for job, pe, sel in sorted(curves(jobs), key=lambda c: (float(c[0].config["f"]), c[1])):
        cfg = job.config
        vary_f = "fig4_ratio" in job.name or float(cfg["f"]) != 0.3
        label = f"f = {cfg['f']:g}" if vary_f else f"Pe = {pe:g}"
        col = 1 if vary_f else 0
        obs = read_trajectory(job.path).observables
        t = obs["gamma"]["time"]
        t_max = a.t_max if a.t_max is not None else float(t[-1])
        out = {"job": job.name, "N": cfg["N"], "Pe": pe, "f": cfg["f"],
               "replicas": len(sel), "t_final": float(t[-1]), "fit_t_min": a.t_min,
               "fit_t_max": t_max}
        means = {}
        for r, name in enumerate(("gamma", "M")):
            v = obs[name]["value"]
            Y = (v[None, :] if v.ndim == 1 else v.T)[sel]
            Yn = Y / Y[:, :1]
            mean = replica_average(Yn).mean
            means[name] = replica_average(Y).mean
            p = fit(t, Y, a.t_min, t_max)
            out[f"{name}_exponent"], out[f"{name}_exponent_err"] = p.exponent, p.exponent_err
            ax[r, col].loglog(t[1:], mean[1:], label=f"{label}: {p.exponent:.3f} ± "
                              f"{p.exponent_err:.3f}")
            tt = np.geomspace(max(a.t_min, t[1]), t_max, 20)
            ax[r, col].loglog(tt, p(tt), "k--", lw=0.8)
        ax[0, 2].loglog(means["M"], means["gamma"], ".", ms=2, label=label)
        rows.append(out)
    for c, what in enumerate(("Pe (f = 0.3)", "type ratio (Pe = 0.4)")):
        ax[0, c].set_ylabel(r"$\gamma/\gamma_0$")
        ax[1, c].set_ylabel(r"$M/M_0$")
        for r in range(2):
            ax[r, c].set_xlabel(r"$t/\tau_R$")
            if ax[r, c].get_legend_handles_labels()[0]:  # a sweep may be absent
                ax[r, c].legend(frameon=False, fontsize=8, title=f"varying {what}")
    mm = np.geomspace(1, 100, 10)
    ax[0, 2].loglog(mm, 0.7 * mm ** -0.5, "k--", lw=0.8, label=r"$M^{-1/2}$")
    ax[0, 2].set_xlabel("M")
    ax[0, 2].set_ylabel(r"$\gamma$")
    ax[0, 2].legend(frameon=False, fontsize=8)
    ax[1, 2].set_axis_off()
    fig.tight_layout()
    fig.savefig(a.out / "fig4.png", dpi=100)
    with open(a.out / "fig4.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    for r in rows:
        print(f"{r['job']} (Pe = {r['Pe']:g}, f = {r['f']:g}, {r['replicas']} replica(s)): "
              f"gamma ~ t^({r['gamma_exponent']:.3f} ± {r['gamma_exponent_err']:.3f})"
              f", M ~ t^({r['M_exponent']:.3f} ± {r['M_exponent_err']:.3f}) over "
              f"[{r['fit_t_min']:g}, {r['fit_t_max']:g}]")


if __name__ == "__main__":
    main()
