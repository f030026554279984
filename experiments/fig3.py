"""Paper Fig. 3: steady-state gamma vs Lambda for several Pe, the Pe x Lambda diagram,
and the binodals c_in, c_out vs 1/Lambda and vs Pe.

Reads the jobs of ``+experiment=fig3`` (mixed starts) and ``+experiment=fig3_segregated``
(segregated starts, used where the paper uses them: Pe <= 0.2 and Lambda > 1), under
``outputs/fig3`` by default. Steady-state values are means over ``t >= --t-min``
(default: the second half of each run) with a blocking error bar; runs of several
seeds (``seed=...`` jobs) are averaged. Where both starts were run at one (Pe, Lambda),
the other start is drawn too (open markers, ``gamma_other_start`` in the CSV): a mixed
start approaches the steady state from above, a segregated one from below. Each point
also gets ``gamma_drift``, the change of gamma between the two halves of its averaging
window; the script lists the points that still move. Where several Lambda values ran
from the same start (``+experiment=fig3_common_start``), their differences are also
compared start by start (``fig3_paired.csv``). Writes ``experiments/fig3/fig3.png``,
``fig3.csv`` and ``fig3_paired.csv``.
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from torchrings import read_trajectory
from torchrings.analysis import steady_state_mean
from torchrings.config import replica_seeds
from torchrings.sweep import find_jobs

HERE = Path(__file__).parent / "fig3"
OBSERVABLES = ("gamma", "c_in", "c_out")
#: A point counts as steady when its gamma moved less than this between the two halves
#: of the averaging window (``gamma_drift`` in the CSV).
STEADY_DRIFT = 0.02


def steady_points(runs: Path, t_min: float | None, t_max: float | None = None,
                  series: dict | None = None) -> list[dict]:
    """One row per (job, replica): Pe, Lambda, init, seed and the steady-state observables
    over ``t_min <= t <= t_max`` (defaults: the second half of the run up to its end).
    ``series``, if given, receives ``(t, gamma)`` per ``(Pe, Lambda, init, seed)``."""
    rows = []
    for job in find_jobs(runs):
        cfg = job.config
        try:
            traj = read_trajectory(job.path)
        except FileNotFoundError:  # a job that has not written its first segment yet
            print(f"skipping {job.path}: no trajectory yet")
            continue
        lams = cfg.get("replica_Lambda") or [cfg["Lambda"]] * int(cfg["replicas"])
        seeds = replica_seeds(cfg)
        t = traj.observables["gamma"]["time"]
        keep = t <= t_max if t_max is not None else np.ones(t.shape, dtype=bool)
        t = t[keep]
        t0 = t_min if t_min is not None else 0.5 * t[-1]
        if not t.size or t[-1] < t0:  # a young campaign run: nothing in the window yet
            print(f"skipping {job.path.name}: at t = {t[-1] if t.size else 0:g}, not yet in "
                  f"the window (from t = {t0:g})")
            continue
        for b, lam in enumerate(lams):
            row = {"Pe": float(cfg["Pe"]), "Lambda": float(lam), "init": cfg["init"],
                   "seed": seeds[b], "t_final": float(t[-1])}
            values = {}
            for name in OBSERVABLES:
                v = traj.observables[name]["value"][keep]
                values[name] = v = v if v.ndim == 1 else v[:, b]
                s = steady_state_mean(v, t, t_min=t0)
                row[name], row[f"{name}_err"] = s.mean, s.stderr
            g = values["gamma"]
            row["gamma_drift"] = drift(g, t, t0)
            if series is not None:
                series[(row["Pe"], row["Lambda"], row["init"], row["seed"])] = (t, g)
            rows.append(row)
    return rows


def drift(y: np.ndarray, t: np.ndarray, t0: float) -> float:
    """Mean of ``y`` over the second half of the window ``t >= t0`` minus its mean over
    the first half: how far the series still moves (0 in a steady state)."""
    mid = 0.5 * (t0 + t[-1])
    late, early = y[t >= mid], y[(t >= t0) & (t < mid)]
    return float(np.nanmean(late) - np.nanmean(early)) if late.size and early.size else 0.0


def mean_and_error(v: np.ndarray, e: np.ndarray) -> tuple[float, float]:
    """Mean of independent runs' values ``v`` with the larger of two error bars: their
    spread (``std / sqrt(n)``, n >= 2) and their own errors ``e`` combined
    (``sqrt(sum e^2) / n``)."""
    n = len(v)
    spread = float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0
    return float(v.mean()), max(spread, float(np.sqrt((e * e).sum()) / n))


def aggregate(rows: list[dict]) -> list[dict]:
    """Average the seeds of each (Pe, Lambda, init): the mean of the runs' means, with
    the larger of two error bars, the seeds' spread (``std / sqrt(n)``, n >= 2) and the
    runs' own blocking errors combined (``sqrt(sum err^2) / n``)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["Pe"], r["Lambda"], r["init"]), []).append(r)
    out = []
    for (pe, lam, init), rs in sorted(groups.items()):
        row = {"Pe": pe, "Lambda": lam, "init": init, "n_seeds": len(rs),
               "t_final": min(r["t_final"] for r in rs)}
        for name in OBSERVABLES:
            row[name], row[f"{name}_err"] = mean_and_error(
                np.array([r[name] for r in rs]), np.array([r[f"{name}_err"] for r in rs]))
        row["gamma_drift"] = float(np.mean([r["gamma_drift"] for r in rs]))
        out.append(row)
    return out


def paired_steps(rows: list[dict]) -> list[dict]:
    """gamma's steps in Lambda compared on common starts (``replica_seed``): for each
    (Pe, start) and each pair of neighbouring Lambda values run from the same seed, the
    drop ``gamma(Lambda_lo) - gamma(Lambda_hi)`` (positive: decreasing in Lambda),
    averaged over the seeds that have both, with the larger of their spread (n >= 2) and
    the blocking errors combined. The spread of the random starts, which dominates where
    the state is slow, cancels from these differences. Takes :func:`steady_points`' rows;
    pairs come only from seeds run at two or more Lambda values."""
    by_start: dict[tuple, dict[float, dict]] = {}
    for r in rows:
        by_start.setdefault((r["Pe"], r["init"], r["seed"]), {})[r["Lambda"]] = r
    steps: dict[tuple, list[tuple[float, float]]] = {}
    for (pe, init, _), runs in by_start.items():
        lams = sorted(runs)
        for lo, hi in zip(lams, lams[1:], strict=False):
            steps.setdefault((pe, init, lo, hi), []).append(
                (runs[lo]["gamma"] - runs[hi]["gamma"],
                 float(np.hypot(runs[lo]["gamma_err"], runs[hi]["gamma_err"]))))
    out = []
    for (pe, init, lo, hi), de in sorted(steps.items()):
        d, e = np.array(de).T
        drop, err = mean_and_error(d, e)
        out.append({"Pe": pe, "init": init, "Lambda_lo": lo, "Lambda_hi": hi,
                    "n_starts": len(d), "drop": drop, "drop_err": err})
    return out


def reversals(rows: list[dict]) -> list[tuple[float, float, float, float]]:
    """Where gamma rises from one Lambda to the next in ``rows`` (one Pe, sorted by
    Lambda): ``(Lambda_lo, Lambda_hi, rise, error of the rise)``."""
    out = []
    for lo, hi in zip(rows, rows[1:], strict=False):
        rise = hi["gamma"] - lo["gamma"]
        if rise > 0:
            out.append((lo["Lambda"], hi["Lambda"], rise,
                         float(np.hypot(lo["gamma_err"], hi["gamma_err"]))))
    return out


#: Rises of gamma smaller than this are ties: about one contact changing type among the
#: ~150 type-1 rings of N = 500 (gamma averages n_2/(n_1 + n_2) over them, ~6 contacts
#: each). The frozen single clusters of the segregated start at Pe <= 0.2 differ by less.
GAMMA_RESOLUTION = 1e-3


def monotonicity(rows: list[dict], n_sigma: float = 2.0,
                 atol: float = GAMMA_RESOLUTION) -> str:
    """'monotonically decreasing' if gamma never rises with Lambda; 'decreasing within
    errors' if every rise is below ``n_sigma`` times its error bar or below ``atol``;
    else 'NOT monotonic'. The rises are listed."""
    rises = reversals(rows)
    if not rises:
        return "monotonically decreasing"
    listed = ", ".join(f"Lambda {lo:g}->{hi:g} {r:+.2g}+-{e:.2g}" for lo, hi, r, e in rises)
    if all(r <= max(n_sigma * e, atol) for _, _, r, e in rises):
        return (f"decreasing within errors (rises below {n_sigma:g} sigma or "
                f"{atol:g}: {listed})")
    return f"NOT monotonic (rises: {listed})"


def choose(rows: list[dict], seg_pe_max: float) -> list[dict]:
    """The paper's choice of start, segregated for Pe <= seg_pe_max and Lambda > 1, one
    row per (Pe, Lambda) from :func:`aggregate`'s rows (the other start if the chosen one
    was not run). Where the other start was run too, its gamma is kept beside it
    (``gamma_other_start``): the two starts bracket the steady state from both sides."""
    by_key: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        by_key.setdefault((r["Pe"], r["Lambda"]), {})[r["init"]] = r
    out = []
    for (pe, lam), starts in sorted(by_key.items()):
        want = "segregated" if pe <= seg_pe_max and lam > 1 else "mixed"
        row = dict(starts.get(want) or next(iter(starts.values())))
        other = [s for k, s in starts.items() if k != row["init"]]
        row["gamma_other_start"] = other[0]["gamma"] if other else float("nan")
        row["gamma_other_start_err"] = other[0]["gamma_err"] if other else float("nan")
        out.append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=Path("outputs/fig3"))
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--t-min", type=float, default=None,
                    help="start of the averaging window (default: half of its end)")
    ap.add_argument("--t-max", type=float, default=None,
                    help="end of the averaging window (default: each run's end); a common "
                         "--t-max compares runs of different lengths at the same time")
    ap.add_argument("--seg-pe-max", type=float, default=0.2)
    a = ap.parse_args()
    if a.t_min is not None and a.t_max is not None and a.t_min >= a.t_max:
        ap.error(f"--t-min {a.t_min:g} must be below --t-max {a.t_max:g}")
    series: dict = {}
    points = steady_points(a.runs, a.t_min, a.t_max, series)
    rows = choose(aggregate(points), a.seg_pe_max)
    paired = paired_steps(points)
    if not rows:
        raise SystemExit(f"no jobs under {a.runs}")
    a.out.mkdir(parents=True, exist_ok=True)
    pes = sorted({r["Pe"] for r in rows})
    lams = sorted({r["Lambda"] for r in rows})
    # seeds run at several Lambda values (common starts), per Pe: the fourth row
    runs_per_start = Counter((pe, seed) for pe, _, init, seed in series if init == "mixed")
    common: dict[float, set[int]] = {}
    for (pe, seed), n in runs_per_start.items():
        if n > 1:
            common.setdefault(pe, set()).add(seed)
    rows_fig = 4 if common else 3
    fig = Figure(figsize=(13, 4.3 * rows_fig))
    FigureCanvasAgg(fig)
    ax = fig.subplots(rows_fig, 2)
    for pe in pes:
        sel = [r for r in rows if r["Pe"] == pe]
        line = ax[0, 0].errorbar([r["Lambda"] for r in sel], [r["gamma"] for r in sel],
                                 yerr=[r["gamma_err"] for r in sel], marker="o", capsize=2,
                                 label=f"Pe = {pe:g}")
        alt = [r for r in sel if np.isfinite(r["gamma_other_start"])]
        if alt:  # the other start: open markers, same colour
            ax[0, 0].errorbar([r["Lambda"] for r in alt], [r["gamma_other_start"] for r in alt],
                              yerr=[r["gamma_other_start_err"] for r in alt], marker="o",
                              mfc="none", ls=":", capsize=2, color=line[0].get_color())
    ax[0, 0].set_xscale("log")
    ax[0, 0].set_xlabel(r"$\Lambda$")
    ax[0, 0].set_ylabel(r"steady-state $\langle\gamma\rangle$")
    ax[0, 0].set_title("filled: the paper's start (mixed; segregated for low Pe, "
                       "Lambda > 1); open: the other start", fontsize=8)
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
    # gamma(t) of both starts at the two highest Pe: the mixed start comes from above, the
    # segregated from below; where they meet, the point is steady
    show = [v for v in (1.5, 3.0, 10.0) if v in lams] or lams[-3:]
    colours = dict(zip(show, ("C0", "C1", "C2"), strict=False))
    for col, pe in enumerate(pes[-2:]):
        axt = ax[2, col]
        for (spe, lam, init, seed), (t, g) in sorted(series.items()):
            if spe != pe or lam not in colours:
                continue
            axt.plot(t, g, color=colours[lam], lw=0.8, ls="-" if init == "mixed" else "--",
                     label=f"$\\Lambda$ = {lam:g}, {init}, seed {seed}")
        axt.set_xlabel(r"$t / \tau_R$")
        axt.set_ylabel(r"$\gamma$")
        axt.set_title(f"Pe = {pe:g}: both starts", fontsize=9)
        axt.legend(frameon=False, fontsize=6)
    # gamma(t) of the Lambda values run from one start: the ordering in Lambda without
    # the spread of the random starts
    for col, pe in enumerate(sorted(common)[:2]):
        axc = ax[3, col]
        seeds = sorted(common[pe])
        mine = {k: v for k, v in series.items()
                if k[0] == pe and k[2] == "mixed" and k[3] in seeds}
        lams_c = sorted({k[1] for k in mine})
        for (_, lam, _, seed), (t, g) in sorted(mine.items()):
            axc.plot(t, g, lw=0.8, color=f"C{lams_c.index(lam)}",
                     ls=("-", "--", ":", "-.")[seeds.index(seed) % 4],
                     label=f"$\\Lambda$ = {lam:g}, seed {seed}")
        axc.set_xlabel(r"$t / \tau_R$")
        axc.set_ylabel(r"$\gamma$")
        axc.set_title(f"Pe = {pe:g}: Lambda values on common starts (one line style "
                      "per start)", fontsize=9)
        axc.legend(frameon=False, fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(a.out / "fig3.png", dpi=100)
    with open(a.out / "fig3.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    if paired:
        with open(a.out / "fig3_paired.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(paired[0]))
            w.writeheader()
            w.writerows(paired)
    for pe in pes:
        sel = [r for r in rows if r["Pe"] == pe]
        g = [r["gamma"] for r in sel]
        print(f"Pe = {pe:g}: gamma(Lambda) = {np.round(g, 3).tolist()} "
              f"{monotonicity(sel)}")
        alt = [(r["Lambda"], r["gamma_other_start"]) for r in rows
               if r["Pe"] == pe and np.isfinite(r["gamma_other_start"])]
        moving = [f"Lambda {r['Lambda']:g} ({r['gamma_drift']:+.3f})" for r in rows
                  if r["Pe"] == pe and abs(r["gamma_drift"]) > STEADY_DRIFT]
        if moving:
            print(f"         still moving (|drift| > {STEADY_DRIFT}): " + ", ".join(moving))
        if alt:
            print("         other start: " + ", ".join(f"Lambda {lam:g}: {g:.3f}"
                                                       for lam, g in alt))
        pairs = [p for p in paired if p["Pe"] == pe]
        if pairs:
            print("         on common starts, drop of gamma: " + ", ".join(
                f"Lambda {p['Lambda_lo']:g}->{p['Lambda_hi']:g} {p['drop']:+.3f}"
                f"+-{p['drop_err']:.3f} ({p['n_starts']})" for p in pairs))


if __name__ == "__main__":
    main()
