"""Paper Fig. 4: coarsening at Lambda = 10: gamma(t)/gamma_0 and M(t)/M_0 on log-log axes
with fitted power laws, their effective exponents, gamma vs M, and percolation.

Reads the jobs of ``+experiment=fig4`` (Pe sweep), ``+experiment=fig4_ratio`` (type ratios)
and ``+experiment=fig4_size`` (system sizes) under the ``--runs`` folders. Curves are
grouped by ``(N, Pe, f)`` (and the rest of the physics): replicas of one group from
different jobs are pooled, a seed that appears twice counted once (the longer run kept).

- ``fig4.csv``: one row per (job, Pe): least-squares fits of log(y/y0) vs log t over
  ``[--t-min, --t-max]`` (log-binned), error bars from the spread over the job's replicas
  where there are several, else from the fit (unchanged columns).
- ``fig4_local_slopes.csv`` (``quantity, N, Pe, f, t, lambda_eff, lambda_eff_err,
  replicas``): the effective exponent ``d ln y / d ln t`` of each group's replica-averaged
  gamma and M in log-spaced sliding windows (``analysis.local_slopes``; ``--window-decades``
  wide, ``--points-per-decade`` centres), its error the standard error over replicas.
- ``fig4_percolation.csv``: per job, Pe and frame: ``c_in`` (fraction of the type-1 rings
  in the largest cluster), the fraction of replicas whose largest type-1 cluster spans the
  arena (``observables.type1_spanning``), the cluster's extent, and the packing fraction
  inside ``R0 - --density-margin`` (``observables.interior_packing_fraction``) beside the
  nominal phi.

Rows of the existing CSVs in ``--out`` whose job (for the local slopes: whose (N, Pe, f))
is not among the runs read are kept (``--drop-missing`` drops them), so that results
whose raw runs are gone survive a regeneration. Writes ``fig4.png`` beside them.
"""

from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from torchrings import read_trajectory
from torchrings.analysis import (
    LocalSlopes,
    PowerLawFit,
    fit_power_law,
    fit_power_law_replicas,
    local_slopes,
    replica_average,
)
from torchrings.config import PHYSICS_KEYS, model_params, replica_seeds
from torchrings.observables import (
    interior_packing_fraction,
    neighbor_cutoff,
    type1_spanning,
)
from torchrings.sweep import JobInfo, find_jobs

HERE = Path(__file__).parent / "fig4"
QUANTITIES = ("gamma", "M")
LOGGED = QUANTITIES + ("c_in",)  # series pooled per group (c_in for the plot only)
FIT_COLUMNS = ["job", "N", "Pe", "f", "replicas", "t_final", "fit_t_min", "fit_t_max",
               "gamma_exponent", "gamma_exponent_err", "M_exponent", "M_exponent_err"]
SLOPE_COLUMNS = ["quantity", "N", "Pe", "f", "t", "lambda_eff", "lambda_eff_err", "replicas"]
PERC_COLUMNS = ["job", "N", "Pe", "f", "t", "replicas", "c_in", "c_in_err", "spans",
                "extent", "extent_err", "phi", "r_in", "phi_interior", "phi_interior_err",
                "phi_interior_nominal"]
#: The candidate exponents: (gamma, M) of diffusion-limited coalescence (-1/3, 2/3) and of
#: the slower -1/4, 1/2 (MODEL.md, "What the paper reports", Fig. 4).
CANDIDATES = {"gamma": (-1 / 3, -1 / 4), "M": (2 / 3, 1 / 2)}
CANDIDATE_NAMES = {"gamma": ("-1/3", "-1/4"), "M": ("2/3", "1/2")}


def fit(t: np.ndarray, Y: np.ndarray, t_min: float, t_max: float) -> PowerLawFit:
    """Power-law fit of the rows of ``Y`` (replica spread as error bar where R > 1)."""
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


def physics_key(cfg: dict[str, Any], pe: float) -> tuple:
    """What makes replicas poolable: the physics (Pe per curve) and the start."""
    return tuple((k, float(pe) if k == "Pe" else cfg.get(k)) for k in PHYSICS_KEYS) + (
        ("init", cfg.get("init")),)


@dataclass
class Group:
    """The replicas of one ``(N, Pe, f)`` (and physics), pooled over jobs."""

    N: int
    Pe: float
    f: float
    key: tuple
    series: dict[int, tuple[np.ndarray, dict[str, np.ndarray]]] = field(default_factory=dict)
    jobs: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        return f"N = {self.N:g}, Pe = {self.Pe:g}, f = {self.f:g}"

    def add(self, seed: int, t: np.ndarray, ys: dict[str, np.ndarray]) -> None:
        old = self.series.get(seed)
        if old is None or t[-1] > old[0][-1]:
            self.series[seed] = (t, ys)

    def aligned(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Union of the replicas' times and ``(R, T)`` NaN-padded series per quantity."""
        ts = [np.round(s[0], 6) for s in self.series.values()]
        t = np.unique(np.concatenate(ts))
        out = {}
        for name in LOGGED:
            Y = np.full((len(ts), t.size), np.nan)
            for r, (tr, (_, ys)) in enumerate(zip(ts, self.series.values(), strict=True)):
                if name in ys:
                    Y[r, np.searchsorted(t, tr)] = ys[name]
            out[name] = Y
        return t, out


def series_of(obs: dict[str, dict[str, np.ndarray]], name: str, sel: list[int]) -> np.ndarray:
    v = obs[name]["value"]
    return (v[None, :] if v.ndim == 1 else v.T)[sel]


def percolation(job: JobInfo, traj: Any, pe: float, sel: list[int], margin: float
                ) -> list[dict[str, Any]]:
    """One row per frame: c_in, spanning and interior density over the replicas ``sel``."""
    cfg = job.config
    p = model_params(cfg)[sel[0]]
    r_margin = min(margin, 0.5 * p.R0)  # (tiny test systems: keep half the arena)
    rows = []
    for k, t in enumerate(traj.times):
        per = []
        for b in sel:
            ring = traj.system == b
            pos = traj.positions[k][ring]
            span = type1_spanning(pos.mean(axis=1), traj.types[ring], p.R0, neighbor_cutoff(p))
            dens = interior_packing_fraction(pos, p.R0, p.A_r, p.sigma, r_margin)
            per.append((span.c_in, float(span.spans), span.extent, dens.phi,
                        dens.phi_nominal, dens.r_in))
        avg = replica_average(np.array(per))  # rows: replicas
        rows.append({"job": job.name, "N": cfg["N"], "Pe": pe, "f": cfg["f"], "t": float(t),
                     "replicas": len(sel), "c_in": avg.mean[0], "c_in_err": avg.stderr[0],
                     "spans": avg.mean[1], "extent": avg.mean[2], "extent_err": avg.stderr[2],
                     "phi": p.phi, "r_in": avg.mean[5], "phi_interior": avg.mean[3],
                     "phi_interior_err": avg.stderr[3], "phi_interior_nominal": avg.mean[4]})
    return rows


def n_sigma(value: float, err: float, target: float) -> float:
    """Distance of ``value`` from ``target`` in error bars (NaN without an error bar)."""
    return (value - target) / err if err > 0 and math.isfinite(err) else math.nan


def verdict(name: str, value: float, err: float) -> str:
    """``value +- err`` and its distance in error bars from the two candidate exponents."""
    parts = [f"{n_sigma(value, err, c):+.1f} sigma from {s}"
             for c, s in zip(CANDIDATES[name], CANDIDATE_NAMES[name], strict=True)]
    return f"{value:.3f} +- {err:.3f} ({', '.join(parts)})"


def merge(old: list[dict[str, str]], new: list[dict[str, Any]], present: set,
          key: Callable[[dict[str, Any]], Any]) -> list[dict[str, Any]]:
    """``new`` plus the ``old`` rows whose ``key(row)`` is not in ``present``."""
    return [r for r in old if key(r) not in present] + new


def read_csv(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write_csv(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def _fkey(N: Any, pe: Any, f: Any) -> tuple[int, float, float]:
    return int(float(N)), round(float(pe), 9), round(float(f), 9)


def style_maps(groups: list[Group]) -> tuple[dict, dict]:
    """Line style per N (the largest solid) and a colour per value of Pe, f and N."""
    ns = sorted({g.N for g in groups}, reverse=True)
    styles = ["-", "--", ":", "-."]
    ls = {n: styles[k % len(styles)] for k, n in enumerate(ns)}
    cycle = ["C0", "C1", "C2", "C3", "C4", "C5", "C6", "C7", "C8", "C9"]
    col: dict = {}
    for what, vals in (("Pe", sorted({g.Pe for g in groups})), ("f", sorted({g.f for g in groups})),
                       ("N", ns)):
        for k, v in enumerate(vals):
            col[(what, v)] = cycle[k % len(cycle)]
    return ls, col


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, nargs="+", default=[Path("outputs/fig4")],
                    help="output folders of the sweeps (several allowed)")
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--t-min", type=float, default=10.0)
    ap.add_argument("--t-max", type=float, default=None)
    ap.add_argument("--window-decades", type=float, default=0.5,
                    help="width of the local-slope windows, in decades of t")
    ap.add_argument("--points-per-decade", type=int, default=8)
    ap.add_argument("--slope-t-min", type=float, default=10.0,
                    help="earliest time of the local-slope windows")
    ap.add_argument("--density-margin", type=float, default=10.0,
                    help="interior density inside R0 - this (sigma)")
    ap.add_argument("--drop-missing", action="store_true",
                    help="do not keep the old CSV rows of jobs not among the runs")
    a = ap.parse_args()
    jobs = [job for runs in a.runs for job in find_jobs(runs)]
    if not jobs:
        raise SystemExit(f"no jobs under {' '.join(map(str, a.runs))}")
    trajs = {}
    for job in jobs:
        try:
            trajs[job.path] = read_trajectory(job.path)
        except FileNotFoundError:
            print(f"{job.name}: no closed trajectory segment yet, skipped")
    jobs = [j for j in jobs if j.path in trajs]
    if not jobs:
        raise SystemExit("none of the jobs has a closed trajectory segment yet")
    a.out.mkdir(parents=True, exist_ok=True)

    fit_rows, perc_rows = [], []
    groups: dict[tuple, Group] = {}
    for job, pe, sel in curves(jobs):
        cfg, traj = job.config, trajs[job.path]
        obs = traj.observables
        t = obs["gamma"]["time"]
        t_max = a.t_max if a.t_max is not None else float(t[-1])
        row = {"job": job.name, "N": cfg["N"], "Pe": pe, "f": cfg["f"], "replicas": len(sel),
               "t_final": float(t[-1]), "fit_t_min": a.t_min, "fit_t_max": t_max}
        for name in QUANTITIES:
            p = fit(t, series_of(obs, name, sel), a.t_min, t_max)
            row[f"{name}_exponent"], row[f"{name}_exponent_err"] = p.exponent, p.exponent_err
        fit_rows.append(row)
        key = physics_key(cfg, pe)
        g = groups.setdefault(key, Group(int(cfg["N"]), pe, float(cfg["f"]), key))
        g.jobs.append(job.name)
        seeds = replica_seeds(cfg)
        for k, b in enumerate(sel):
            g.add(seeds[b], t, {name: series_of(obs, name, sel)[k] for name in LOGGED
                                if name in obs and obs[name]["value"].shape[0] == t.size})
        perc_rows += percolation(job, traj, pe, sel, a.density_margin)

    glist = sorted(groups.values(), key=lambda g: (g.f, g.Pe, g.N))
    seen: dict[tuple, int] = defaultdict(int)
    for g in glist:
        seen[_fkey(g.N, g.Pe, g.f)] += 1
    for k, n in seen.items():
        if n > 1:
            print(f"warning: {n} groups at (N, Pe, f) = {k} differ in other physics; their "
                  "local-slope rows share those keys")

    slope_rows = []
    slopes: dict[tuple, dict[str, LocalSlopes]] = {}
    means: dict[tuple, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    gfits: dict[tuple, dict[str, Any]] = {}
    for g in glist:
        t, Ys = g.aligned()
        means[g.key] = (t, Ys)
        slopes[g.key], gfits[g.key] = {}, {}
        # pooled fit over the times every replica reaches
        t_end = min(s[0][-1] for s in g.series.values())
        t_end = min(t_end, a.t_max) if a.t_max is not None else t_end
        for name in QUANTITIES:
            gfits[g.key][name] = fit(t, Ys[name], a.t_min, t_end)
            ls = local_slopes(t, Ys[name], window_decades=a.window_decades,
                              points_per_decade=a.points_per_decade, t_min=a.slope_t_min,
                              t_max=a.t_max)
            slopes[g.key][name] = ls
            for w in range(ls.t.size):
                if np.isfinite(ls.slope[w]):
                    slope_rows.append({"quantity": name, "N": g.N, "Pe": g.Pe, "f": g.f,
                                       "t": float(ls.t[w]), "lambda_eff": float(ls.slope[w]),
                                       "lambda_eff_err": float(ls.slope_err[w]),
                                       "replicas": int(ls.replicas[w])})

    plot(a, glist, means, slopes, gfits, perc_rows)

    present_jobs = {j.name for j in jobs}
    present_groups = {_fkey(g.N, g.Pe, g.f) for g in glist}
    olds = {}
    for fname, columns, new, present, key in (
            ("fig4.csv", FIT_COLUMNS, fit_rows, present_jobs, lambda r: r["job"]),
            ("fig4_local_slopes.csv", SLOPE_COLUMNS, slope_rows, present_groups,
             lambda r: _fkey(r["N"], r["Pe"], r["f"])),
            ("fig4_percolation.csv", PERC_COLUMNS, perc_rows, present_jobs,
             lambda r: r["job"])):
        old = [] if a.drop_missing else read_csv(a.out / fname)
        rows = merge(old, new, present, key)
        olds[fname] = len(rows) - len(new)
        write_csv(a.out / fname, columns, rows)
    for fname, n in olds.items():
        if n:
            print(f"{fname}: kept {n} earlier row(s) of jobs not among the runs")

    for r in fit_rows:
        head = (f"{r['job']} (N = {r['N']}, Pe = {r['Pe']:g}, f = {r['f']:g}, "
                f"{r['replicas']} replica(s))")
        if not math.isfinite(r["gamma_exponent"]):  # its row says how far it got
            print(f"{head}: at t = {r['t_final']:g}, not yet in the fit window (from "
                  f"t = {r['fit_t_min']:g}): no exponents yet")
            continue
        print(f"{head}: gamma ~ t^({r['gamma_exponent']:.3f} ± "
              f"{r['gamma_exponent_err']:.3f}), M ~ t^({r['M_exponent']:.3f} ± "
              f"{r['M_exponent_err']:.3f}) over [{r['fit_t_min']:g}, {r['fit_t_max']:g}]")
    for g in glist:
        for name in QUANTITIES:
            p = gfits[g.key][name]
            if math.isfinite(p.exponent):
                print(f"{g.label} ({len(g.series)} replica(s), pooled): {name} fitted over "
                      f"t = {p.t_min:g}-{p.t_max:g}: "
                      f"{verdict(name, p.exponent, p.exponent_err)}")
            else:
                print(f"{g.label}: {name}: no pooled fit (no data from t = {a.t_min:g} on)")
            ls = slopes[g.key][name]
            ok = np.flatnonzero(np.isfinite(ls.slope))
            if ok.size == 0:
                print(f"{g.label}: {name}: no local slope (too short)")
                continue
            w = ok[-1]  # the latest window
            print(f"{g.label} ({len(g.series)} replica(s)): lambda_eff({name}) over "
                  f"t = {ls.t_lo[w]:.0f}-{ls.t_hi[w]:.0f} ({ls.replicas[w]} replica(s)): "
                  f"{verdict(name, ls.slope[w], ls.slope_err[w])}")
    for r in perc_rows:
        if r["t"] == max(q["t"] for q in perc_rows if q["job"] == r["job"]
                         and q["Pe"] == r["Pe"]):
            print(f"{r['job']} (Pe = {r['Pe']:g}) at t = {r['t']:g}: c_in = {r['c_in']:.3f}, "
                  f"spans in {r['spans']:.0%} of replicas, extent {r['extent']:.2f} of 2 R0; "
                  f"interior phi = {r['phi_interior']:.4f} (nominal {r['phi']:g}, "
                  f"r < {r['r_in']:.1f})")


def plot(a: argparse.Namespace, glist: list[Group], means: dict, slopes: dict, gfits: dict,
         perc_rows: list[dict[str, Any]]) -> None:
    """4 x 4 panels: columns Pe sweep (f = 0.3), type ratios (Pe = 0.4), system sizes
    (Pe = 0.4, f = 0.3), and gamma vs M / percolation / interior density; rows gamma,
    M, lambda_eff(gamma), lambda_eff(M)."""
    fig = Figure(figsize=(20, 16))
    FigureCanvasAgg(fig)
    ax = fig.subplots(4, 4)
    ls_of, col = style_maps(glist)  # columns 1-3: colour by the varied parameter
    columns = (
        ("Pe (f = 0.3)", lambda g: math.isclose(g.f, 0.3), lambda g: col[("Pe", g.Pe)],
         lambda g: ls_of[g.N], lambda g: f"Pe = {g.Pe:g}, N = {g.N:g}"),
        ("type ratio (Pe = 0.4)", lambda g: math.isclose(g.Pe, 0.4),
         lambda g: col[("f", g.f)], lambda g: ls_of[g.N], lambda g: f"f = {g.f:g}, N = {g.N:g}"),
        ("N (Pe = 0.4, f = 0.3)", lambda g: math.isclose(g.Pe, 0.4) and math.isclose(g.f, 0.3),
         lambda g: col[("N", g.N)], lambda g: "-", lambda g: f"N = {g.N:g}"),
    )
    for c, (what, sel, colour, style, label) in enumerate(columns):
        for g in filter(sel, glist):
            t, Ys = means[g.key]
            R = len(g.series)
            for r, name in enumerate(QUANTITIES):
                Y = Ys[name]
                mean = replica_average(Y / Y[:, :1]).mean
                p = gfits[g.key][name]
                ax[r, c].loglog(t[1:], mean[1:], style(g), color=colour(g), lw=1.2,
                                label=f"{label(g)} ({R}): {p.exponent:.3f} ± "
                                      f"{p.exponent_err:.3f}")
                if np.isfinite(p.exponent) and p.t_max > p.t_min:
                    tt = np.geomspace(p.t_min, p.t_max, 20)
                    ax[r, c].loglog(tt, p(tt), "k--", lw=0.6)
                ls = slopes[g.key][name]
                ok = np.isfinite(ls.slope)
                err = np.where(np.isfinite(ls.slope_err), ls.slope_err, 0.0)
                ax[r + 2, c].errorbar(ls.t[ok], ls.slope[ok], yerr=err[ok], fmt=style(g),
                                      color=colour(g), lw=1.2, capsize=2, ms=3,
                                      label=f"{label(g)} ({R})")
        for r, name in enumerate(QUANTITIES):
            ax[r, c].set_ylabel(r"$\gamma/\gamma_0$" if name == "gamma" else r"$M/M_0$")
            ylab = r"$\lambda_{\rm eff}$ of " + (r"$\gamma$" if name == "gamma" else "$M$")
            ax[r + 2, c].set_ylabel(ylab)
            ax[r + 2, c].set_xscale("log")
            ax[r + 2, c].xaxis.set_minor_formatter(NullFormatter())  # less than a decade
            for v, s, lst in zip(CANDIDATES[name], CANDIDATE_NAMES[name], ("--", ":"),
                                 strict=True):
                ax[r + 2, c].axhline(v, color="k", ls=lst, lw=0.8, label=s)
        for r in range(4):
            ax[r, c].set_xlabel(r"$t/\tau_R$")
            if ax[r, c].get_legend_handles_labels()[0]:  # a sweep may be absent
                ax[r, c].legend(frameon=False, fontsize=7, title=f"varying {what}")
    # column 4: gamma vs M, c_in and spanning, interior density (a colour per group)
    gcol = {g.key: f"C{k % 10}" for k, g in enumerate(glist)}
    for g in glist:
        t, Ys = means[g.key]
        c = gcol[g.key]
        ax[0, 3].loglog(replica_average(Ys["M"]).mean, replica_average(Ys["gamma"]).mean,
                        ls_of[g.N], color=c, lw=1, label=g.label)
        ax[1, 3].plot(t[1:], replica_average(Ys["c_in"]).mean[1:], ls_of[g.N], color=c, lw=1,
                      label=g.label)
    mm = np.geomspace(1, 100, 10)
    ax[0, 3].loglog(mm, 0.7 * mm ** -0.5, "k--", lw=0.8, label=r"$M^{-1/2}$")
    ax[0, 3].set_xlabel("M")
    ax[0, 3].set_ylabel(r"$\gamma$")
    by_curve: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in perc_rows:
        by_curve[(r["job"], r["Pe"])].append(r)
    group_of = {(job, g.Pe): g for g in glist for job in g.jobs}
    for (job, pe), rows in sorted(by_curve.items()):
        t = np.array([r["t"] for r in rows])
        g = group_of[(job, pe)]
        c, ls = gcol[g.key], ls_of[g.N]
        lab = f"{g.label} ({rows[0]['replicas']})"
        ax[1, 3].plot(t, [r["c_in"] for r in rows], "o", color=c, ms=4)
        ax[2, 3].plot(t, [r["spans"] for r in rows], ls, color=c, marker="s", ms=3,
                      label=lab + " (spans)")
        ax[2, 3].plot(t, [r["extent"] for r in rows], ls, color=c, lw=0.6, alpha=0.6)
        ax[3, 3].plot(t, [r["phi_interior"] for r in rows], ls, color=c, marker=".",
                      label=lab)
    phis = sorted({float(r["phi"]) for r in perc_rows})
    for phi in phis:
        ax[3, 3].axhline(phi, color="k", ls="--", lw=0.8, label=f"nominal phi = {phi:g}")
    ax[1, 3].set_ylabel(r"$c_{in}$ = largest type-1 cluster / $N_1$ (dots: frames)")
    ax[2, 3].set_ylabel("fraction of replicas spanning (thin: extent / 2R0)")
    ax[3, 3].set_ylabel(f"interior packing fraction (r < R0 - {a.density_margin:g})")
    for r in range(4):
        if r:
            ax[r, 3].set_xlabel(r"$t/\tau_R$")
            ax[r, 3].set_xscale("symlog", linthresh=10.0)
            ax[r, 3].set_xlim(left=0.0)
        if ax[r, 3].get_legend_handles_labels()[0]:
            ax[r, 3].legend(frameon=False, fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out / "fig4.png", dpi=90)


if __name__ == "__main__":
    main()
