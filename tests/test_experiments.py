"""Every experiment config composes, runs a few steps at tiny N, and its analysis runs."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_module

import torchrings.run  # noqa: F401  (registers the schema and resolvers)

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
TINY = ["N=12", "t_max=0.04", "log_every=0.01", "frame_every=0.02", "snapshot_every=0.04",
        "checkpoint_every=0.02", "progress_every=1000"]
ANALYSIS = {"fig2": "fig2.py", "fig3": "fig3.py", "fig3_segregated": "fig3.py",
            "fig3_common_start": "fig3.py",
            "fig4": "fig4.py", "fig4_ratio": "fig4.py", "fig4_size": "fig4.py"}
FIG4_CSVS = {  # the columns of fig4.py's CSVs (fig4.csv's are fixed by issue 14)
    "fig4.csv": ["job", "N", "Pe", "f", "replicas", "t_final", "fit_t_min", "fit_t_max",
                 "gamma_exponent", "gamma_exponent_err", "M_exponent", "M_exponent_err"],
    "fig4_local_slopes.csv": ["quantity", "N", "Pe", "f", "t", "lambda_eff",
                              "lambda_eff_err", "replicas"],
    "fig4_percolation.csv": ["job", "N", "Pe", "f", "t", "replicas", "c_in", "c_in_err",
                             "spans", "extent", "extent_err", "phi", "r_in", "phi_interior",
                             "phi_interior_err", "phi_interior_nominal"],
}


def _load_script(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # (dataclasses look their module up while being created)
    spec.loader.exec_module(mod)
    return mod


def test_every_experiment_has_an_analysis_script() -> None:
    assert set(EXPERIMENTS) == set(ANALYSIS)
    for script in ANALYSIS.values():
        assert (ROOT / "experiments" / script).is_file()


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_config_composes(name: str) -> None:
    with initialize_config_module(config_module="torchrings.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"+experiment={name}"],
                      return_hydra_config=True)
    assert cfg.hydra.sweeper.params, "an experiment is a sweep"
    assert str(cfg.out).startswith("outputs/")
    if cfg.replica_Lambda is not None:
        assert len(cfg.replica_Lambda) == cfg.replicas


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_runs_tiny_and_analyses(name: str, tmp_path: Path) -> None:
    out = tmp_path / "runs"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "torchrings.run", "-m", f"+experiment={name}",
                           *TINY, f"out={out}"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = [p for p in out.iterdir() if (p / "checkpoints").is_dir()]
    with initialize_config_module(config_module="torchrings.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"+experiment={name}"],
                      return_hydra_config=True)
    n_jobs = 1
    for values in cfg.hydra.sweeper.params.values():
        n_jobs *= len(str(values).split(","))
    assert len(jobs) == n_jobs
    fig_dir = tmp_path / "fig"
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / ANALYSIS[name]),
                           "--runs", str(out), "--out", str(fig_dir)]
                          + (["--t-min", "0.01"] if "fig4" in name else []),
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    pngs = list(fig_dir.glob("*.png"))
    assert len(pngs) == 1 and pngs[0].stat().st_size > 10_000
    assert list(fig_dir.glob("*.csv"))
    if "fig4" in name:
        for fname, columns in FIG4_CSVS.items():
            with open(fig_dir / fname, newline="") as fh:
                assert next(csv.reader(fh)) == columns, fname


def _fake_fig4_job(root: Path, name: str, N: int, f: float, replicas: int, t_end: float,
                   exponent: float, seed: int = 0) -> None:
    """A job directory holding gamma = 0.7 t^exponent, M = 3 t^(-2 exponent) (1% noise)
    and lattice frames, as ``python -m torchrings.run`` writes them."""
    from omegaconf import OmegaConf

    from torchrings.config import RunConfig
    from torchrings.io.h5md import SegmentWriter
    from torchrings.params import ModelParams
    from torchrings.state import init_state

    job = root / name
    (job / ".hydra").mkdir(parents=True)
    cfg = OmegaConf.to_container(OmegaConf.structured(RunConfig))
    cfg.update(N=N, Pe=0.4, f=f, replicas=replicas, seed=seed, Lambda=10.0)
    OmegaConf.save(OmegaConf.create(cfg), job / ".hydra" / "config.yaml")
    p = ModelParams(N=N, f=f)
    st = init_state(p, seed=seed, replicas=replicas)
    w = SegmentWriter(job / "trajectory", st.types.numpy(), st.system.numpy(), cfg, "", p.R0)
    rng = np.random.default_rng(seed)
    for k in range(int(t_end) + 1):
        t = max(float(k), 1.0)
        noise = np.exp(0.01 * rng.standard_normal((2, replicas)))
        w.add_observables(100 * k, float(k), {"gamma": 0.7 * t ** exponent * noise[0],
                                              "M": 3.0 * t ** (-2 * exponent) * noise[1],
                                              "c_in": np.full(replicas, 0.1),
                                              "c_out": np.full(replicas, 0.2)})
        if k % 500 == 0:
            w.add_frame(100 * k, float(k), st.positions.numpy())
        if k % 1000 == 0 and k:
            w.flush()
    w.flush()


def test_fig4_local_slopes_pooling_and_kept_rows(tmp_path: Path) -> None:
    """fig4.py on synthetic power laws: the local slopes recover the exponents per N, the
    replicas of one (N, Pe, f) are pooled over jobs with a repeated seed counted once,
    and the rows of fig4.csv whose raw runs are gone are kept."""
    runs, out = tmp_path / "runs", tmp_path / "fig"
    _fake_fig4_job(runs, "+experiment=fig4,N=100,replicas=3", 100, 0.3, 3, 2000, -0.25)
    _fake_fig4_job(runs, "+experiment=fig4_size,N=100,replicas=2", 100, 0.3, 2, 1000, -0.25)
    _fake_fig4_job(runs, "+experiment=fig4,N=300,replicas=2", 300, 0.5, 2, 1000, -1 / 3)
    out.mkdir()
    old = {c: "1" for c in FIG4_CSVS["fig4.csv"]}
    with open(out / "fig4.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(old))
        w.writeheader()
        w.writerows([{**old, "job": "gone"},
                     {**old, "job": "+experiment=fig4,N=300,replicas=2"}])  # replaced
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "fig4.py"), "--runs",
                           str(runs), "--out", str(out), "--t-min", "100"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out / "fig4.csv", newline="") as fh:
        fits = list(csv.DictReader(fh))
    assert [r["job"] for r in fits][0] == "gone" and len(fits) == 4
    new = next(r for r in fits if r["job"] == "+experiment=fig4,N=300,replicas=2")
    assert float(new["gamma_exponent"]) == pytest.approx(-1 / 3, abs=0.01)
    with open(out / "fig4_local_slopes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    small = [r for r in rows if r["quantity"] == "gamma" and r["N"] == "100"]
    big = [r for r in rows if r["quantity"] == "M" and r["N"] == "300"]
    assert small and big
    # seeds 0, 1 of the second job repeat the first's: 3 replicas, not 5
    assert {r["replicas"] for r in small} == {"3"}
    for r, target in [(r, -0.25) for r in small] + [(r, 2 / 3) for r in big]:
        assert float(r["lambda_eff"]) == pytest.approx(target, abs=0.01)
        assert 0 < float(r["lambda_eff_err"]) < 0.01
    assert max(float(r["t"]) for r in small) == pytest.approx(1000.0)  # window 562-1778
    with open(out / "fig4_percolation.csv", newline="") as fh:
        perc = list(csv.DictReader(fh))
    assert {r["t"] for r in perc} == {"0.0", "500.0", "1000.0", "1500.0", "2000.0"}
    for r in perc:  # lattice frames: the interior is at phi
        assert float(r["phi_interior"]) == pytest.approx(0.895, rel=0.03)


def test_fig4_run_short_of_the_fit_window_says_so(tmp_path: Path) -> None:
    """A job that has not reached ``--t-min`` yet (a young campaign run) gets its row in
    fig4.csv with ``t_final`` (how far it got) and no exponents, and the printout says so
    instead of printing NaN exponents; a job beside it is fitted as usual."""
    runs, out = tmp_path / "runs", tmp_path / "fig"
    _fake_fig4_job(runs, "+experiment=fig4,N=100,replicas=2", 100, 0.3, 2, 1000, -0.25)
    _fake_fig4_job(runs, "+experiment=fig4,N=300,replicas=2", 300, 0.3, 2, 60, -0.25)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "fig4.py"), "--runs",
                           str(runs), "--out", str(out), "--t-min", "100"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert ("+experiment=fig4,N=300,replicas=2 (N = 300, Pe = 0.4, f = 0.3, 2 replica(s)): "
            "at t = 60, not yet in the fit window (from t = 100): no exponents yet"
            ) in proc.stdout
    assert "N = 300, Pe = 0.4, f = 0.3: gamma: no pooled fit (no data from t = 100 on)" \
        in proc.stdout
    assert "nan" not in proc.stdout.split("lambda_eff")[0]
    with open(out / "fig4.csv", newline="") as fh:
        fits = {r["job"]: r for r in csv.DictReader(fh)}
    young = fits["+experiment=fig4,N=300,replicas=2"]
    old = fits["+experiment=fig4,N=100,replicas=2"]
    assert float(young["t_final"]) == 60.0 and young["gamma_exponent"] == "nan"
    assert float(old["gamma_exponent"]) == pytest.approx(-0.25, abs=0.01)


def test_fig3_skips_a_run_short_of_the_window(tmp_path: Path, capsys) -> None:
    """A Fig. 3 job that has not reached ``--t-min`` yet (a young campaign run) is left
    out with a line that says how far it got, instead of giving NaN steady states (which
    the monotonicity check then called "monotonically decreasing")."""
    fig3 = _load_script("fig3")
    runs = tmp_path / "runs"
    _fake_fig4_job(runs, "+experiment=fig3,Pe=0.4", 100, 0.3, 2, 1000, -0.25)
    _fake_fig4_job(runs, "+experiment=fig3,Pe=0.8", 100, 0.3, 2, 60, -0.25)
    rows = fig3.steady_points(runs, t_min=100.0)
    assert len(rows) == 2 and all(r["t_final"] == 1000.0 for r in rows)
    assert all(r["gamma"] == pytest.approx(0.7 * 550 ** -0.25, rel=0.1) for r in rows)
    assert ("skipping +experiment=fig3,Pe=0.8: at t = 60, not yet in the window "
            "(from t = 100)") in capsys.readouterr().out


def test_fig4_curves_split_replicas_by_pe() -> None:
    """A job whose replicas run different Pe (``replica_Pe``) gives one curve per Pe with
    that Pe's replicas; a plain job gives one curve with all of them."""
    from types import SimpleNamespace

    fig4 = _load_script("fig4")
    mixed = SimpleNamespace(config={"Pe": 0.4, "replicas": 4, "replica_Pe": [0.8, 0.2, 0.8, 0.4]})
    plain = SimpleNamespace(config={"Pe": 0.4, "replicas": 2, "replica_Pe": None})
    got = [(c[1], c[2]) for c in fig4.curves([mixed, plain])]
    assert got == [(0.2, [1]), (0.4, [3]), (0.8, [0, 2]), (0.4, [0, 1])]


def test_fig3_averages_seeds_and_keeps_the_other_start() -> None:
    """Seeds of one (Pe, Lambda, start) are averaged with the seeds' spread as error bar;
    the paper's start is chosen and the other start is kept beside it."""
    fig3 = _load_script("fig3")

    def row(pe, lam, init, seed, g, err=0.01):
        return {"Pe": pe, "Lambda": lam, "init": init, "seed": seed, "t_final": 1000.0,
                "gamma_drift": -0.01 * seed,
                **{name: g for name in fig3.OBSERVABLES},
                **{f"{name}_err": err for name in fig3.OBSERVABLES}}

    rows = [row(0.4, 2.0, "mixed", 0, 0.4), row(0.4, 2.0, "mixed", 100, 0.6),
            row(0.4, 2.0, "segregated", 0, 0.1),
            row(0.1, 2.0, "mixed", 0, 0.7), row(0.1, 2.0, "segregated", 0, 0.1, err=0.02),
            row(0.1, 0.5, "mixed", 0, 0.69)]
    agg = fig3.aggregate(rows)
    mixed = next(r for r in agg if (r["Pe"], r["Lambda"], r["init"]) == (0.4, 2.0, "mixed"))
    assert mixed["n_seeds"] == 2
    assert mixed["gamma"] == pytest.approx(0.5)
    assert mixed["gamma_err"] == pytest.approx(0.1)  # std 0.1414 / sqrt(2), not 0.01
    assert mixed["gamma_drift"] == pytest.approx(-0.5)  # mean of 0 and -1
    got = {(r["Pe"], r["Lambda"]): r for r in fig3.choose(agg, seg_pe_max=0.2)}
    assert len(got) == 3
    assert got[(0.4, 2.0)]["init"] == "mixed"
    assert got[(0.4, 2.0)]["gamma_other_start"] == pytest.approx(0.1)
    assert got[(0.1, 2.0)]["init"] == "segregated"
    assert got[(0.1, 2.0)]["gamma"] == pytest.approx(0.1)
    assert got[(0.1, 2.0)]["gamma_other_start"] == pytest.approx(0.7)
    assert got[(0.1, 0.5)]["init"] == "mixed"
    assert np.isnan(got[(0.1, 0.5)]["gamma_other_start"])


def test_fig3_paired_steps_compare_lambda_values_on_common_starts() -> None:
    """Neighbouring Lambda values run from the same seed are differenced start by start:
    an offset shared by one start's runs cancels, so the drop is resolved even though the
    starts' own values differ by more than it; runs of one Lambda per seed give no pair."""
    fig3 = _load_script("fig3")

    def row(lam, seed, g, err=0.002, pe=0.1, init="mixed"):
        return {"Pe": pe, "Lambda": lam, "init": init, "seed": seed, "gamma": g,
                "gamma_err": err}

    offset = {1000: 0.0, 1001: -0.05}  # the starts differ by 0.05
    drop = {0.1: 0.0, 0.5: -0.02, 1.0: -0.03}  # gamma falls by 0.02, then 0.01
    rows = [row(lam, s, 0.75 + offset[s] + drop[lam] + 0.001 * (s - 1000))
            for s in offset for lam in drop]
    rows += [row(0.1, 3, 0.9), row(0.5, 4, 0.6)]  # unpaired: one Lambda per seed
    rows += [row(0.1, 1000, 0.1, init="segregated"), row(0.5, 1000, 0.2, pe=0.4)]
    got = fig3.paired_steps(rows)
    assert [(p["Lambda_lo"], p["Lambda_hi"], p["n_starts"]) for p in got] == [
        (0.1, 0.5, 2), (0.5, 1.0, 2)]
    assert got[0]["drop"] == pytest.approx(0.02)
    assert got[1]["drop"] == pytest.approx(0.01)
    # no spread between the two starts' drops: the blocking errors set the error bar
    assert got[0]["drop_err"] == pytest.approx(np.sqrt(4 * 0.002**2) / 2)


def test_fig3_monotonicity_tells_resolved_rises_from_noise() -> None:
    fig3 = _load_script("fig3")

    def pts(g, err):
        return [{"Lambda": lam, "gamma": v, "gamma_err": err}
                for lam, v in zip((0.1, 1.0, 3.0, 10.0), g, strict=True)]

    assert fig3.monotonicity(pts([0.8, 0.7, 0.2, 0.1], 0.01)) == "monotonically decreasing"
    noisy = fig3.monotonicity(pts([0.8, 0.7, 0.0990, 0.0997], 0.0005))  # +0.0007 < 2 sigma
    assert noisy.startswith("decreasing within errors") and "3->10 +0.0007" in noisy
    assert fig3.monotonicity(pts([0.7, 0.75, 0.2, 0.1], 0.005)).startswith("NOT monotonic")
    # frozen clusters: a rise of 4e-5 with a tiny error bar is a tie (below GAMMA_RESOLUTION)
    frozen = pts([0.8, 0.7, 0.09996, 0.1], 1e-5)
    assert fig3.monotonicity(frozen).startswith("decreasing within errors")
    assert fig3.monotonicity(frozen, atol=0.0).startswith("NOT monotonic")
    assert fig3.reversals(pts([0.7, 0.75, 0.2, 0.1], 0.005)) == [
        (0.1, 1.0, pytest.approx(0.05), pytest.approx(0.005 * np.sqrt(2)))]


def test_fig3_drift_is_zero_when_flat_and_measures_a_trend() -> None:
    fig3 = _load_script("fig3")
    t = np.linspace(0.0, 1000.0, 1001)
    assert fig3.drift(np.full_like(t, 0.7), t, 500.0) == pytest.approx(0.0)
    # y = -1e-4 t over [500, 1000]: the late half's mean is 250 * 1e-4 below the early one
    assert fig3.drift(-1e-4 * t, t, 500.0) == pytest.approx(-0.025, abs=2e-4)
