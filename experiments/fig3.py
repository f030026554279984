"""Paper Fig. 3: steady-state gamma vs Lambda for several Pe, the Pe x Lambda diagram,
and the binodals c_in, c_out vs 1/Lambda and vs Pe.

Reads the jobs of ``+experiment=fig3`` (mixed starts) and ``+experiment=fig3_segregated``
(segregated starts, used where the paper uses them: Pe <= 0.2 and Lambda > 1), under
``outputs/fig3`` by default. Steady-state values are means over ``t >= --t-min``
(default: the second half of each run) with a blocking error bar. Writes
``experiments/fig3/fig3.png`` and ``fig3.csv``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from torchrings import read_trajectory
from torchrings.analysis import steady_state_mean
from torchrings.sweep import find_jobs

HERE = Path(__file__).parent / "fig3"


def steady_points(runs: Path, t_min: float | None) -> list[dict]:
    """One row per (job, replica): Pe, Lambda, init and the steady-state observables."""
    rows = []
    for job in find_jobs(runs):
        cfg = job.config
        traj = read_trajectory(job.path)
        lams = cfg.get("replica_Lambda") or [cfg["Lambda"]] * int(cfg["replicas"])
        t = traj.observables["gamma"]["time"]
        t0 = t_min if t_min is not None else 0.5 * t[-1]
        for b, lam in enumerate(lams):
            row = {"Pe": float(cfg["Pe"]), "Lambda": float(lam), "init": cfg["init"],
                   "t_final": float(t[-1])}
            for name in ("gamma", "c_in", "c_out"):
                v = traj.observables[name]["value"]
                v = v if v.ndim == 1 else v[:, b]
                s = steady_state_mean(v, t, t_min=t0)
                row[name], row[f"{name}_err"] = s.mean, s.stderr
            rows.append(row)
    return rows


def choose(rows: list[dict], seg_pe_max: float) -> list[dict]:
    """The paper's choice of start: segregated for Pe <= seg_pe_max and Lambda > 1."""
    out = {}
    for r in rows:
        want_seg = r["Pe"] <= seg_pe_max and r["Lambda"] > 1
        key = (r["Pe"], r["Lambda"])
        if (r["init"] == "segregated") == want_seg or key not in out:
            if key in out and (out[key]["init"] == "segregated") == want_seg:
                continue
            out[key] = r
    return sorted(out.values(), key=lambda r: (r["Pe"], r["Lambda"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=Path("outputs/fig3"))
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--t-min", type=float, default=None)
    ap.add_argument("--seg-pe-max", type=float, default=0.2)
    a = ap.parse_args()
    rows = choose(steady_points(a.runs, a.t_min), a.seg_pe_max)
    if not rows:
        raise SystemExit(f"no jobs under {a.runs}")
    a.out.mkdir(parents=True, exist_ok=True)
    pes = sorted({r["Pe"] for r in rows})
    lams = sorted({r["Lambda"] for r in rows})
    fig = Figure(figsize=(13, 9))
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 2)
    for pe in pes:
        sel = [r for r in rows if r["Pe"] == pe]
        ax[0, 0].errorbar([r["Lambda"] for r in sel], [r["gamma"] for r in sel],
                          yerr=[r["gamma_err"] for r in sel], marker="o", capsize=2,
                          label=f"Pe = {pe:g}")
    ax[0, 0].set_xscale("log")
    ax[0, 0].set_xlabel(r"$\Lambda$")
    ax[0, 0].set_ylabel(r"steady-state $\langle\gamma\rangle$")
    ax[0, 0].legend(frameon=False)
    grid = np.full((len(pes), len(lams)), np.nan)
    for r in rows:
        grid[pes.index(r["Pe"]), lams.index(r["Lambda"])] = r["gamma"]
    im = ax[0, 1].imshow(grid, origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=1)
    ax[0, 1].set_xticks(range(len(lams)), [f"{v:g}" for v in lams])
    ax[0, 1].set_yticks(range(len(pes)), [f"{v:g}" for v in pes])
    ax[0, 1].set_xlabel(r"$\Lambda$")
    ax[0, 1].set_ylabel("Pe")
    fig.colorbar(im, ax=ax[0, 1], label=r"$\langle\gamma\rangle$")
    for pe in pes[-3:]:
        sel = [r for r in rows if r["Pe"] == pe]
        inv = [1 / r["Lambda"] for r in sel]
        ax[1, 0].plot(inv, [r["c_in"] for r in sel], "o-", label=f"$c_{{in}}$, Pe = {pe:g}")
        ax[1, 0].plot(inv, [r["c_out"] for r in sel], "s--", label=f"$c_{{out}}$, Pe = {pe:g}")
    ax[1, 0].set_xscale("log")
    ax[1, 0].set_xlabel(r"$1/\Lambda$")
    ax[1, 0].set_ylabel("fraction of type-1 rings")
    ax[1, 0].legend(frameon=False, fontsize=8)
    for lam in [v for v in (1.5, 3.0, 10.0) if v in lams] or lams[-3:]:
        sel = [r for r in rows if r["Lambda"] == lam]
        ax[1, 1].plot([r["Pe"] for r in sel], [r["c_in"] for r in sel], "o-",
                      label=f"$c_{{in}}$, $\\Lambda$ = {lam:g}")
        ax[1, 1].plot([r["Pe"] for r in sel], [r["c_out"] for r in sel], "s--",
                      label=f"$c_{{out}}$, $\\Lambda$ = {lam:g}")
    ax[1, 1].set_xlabel("Pe")
    ax[1, 1].legend(frameon=False, fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out / "fig3.png", dpi=100)
    with open(a.out / "fig3.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    for pe in pes:
        g = [r["gamma"] for r in rows if r["Pe"] == pe]
        mono = all(np.diff(g) <= 0)
        print(f"Pe = {pe:g}: gamma(Lambda) = {np.round(g, 3).tolist()} "
              f"{'monotonically decreasing' if mono else 'NOT monotonic'}")


if __name__ == "__main__":
    main()
