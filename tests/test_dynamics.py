"""Dynamics: the Euler-Maruyama step, relaxation, energy descent, reproducibility,
dtypes, replicas, checkpoints, the README example, and CUDA where present."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from conftest import as_numpy, bond_lengths, make_state, shoelace

import torchrings as tr
from torchrings import ModelParams
from torchrings.state import regular_ring

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                  reason="no CUDA device")),
]


def run(params, state, steps, seed=0, **kw):
    sim = tr.Simulation(params, state, seed=seed, **kw)
    sim.run(steps)
    return sim


def total_energy(state, params) -> float:
    return float(sum(v for v in tr.energy_terms(state, params).values()))


# ---------------------------------------------------------------------- the step itself
def test_one_step_is_model_md_euler_maruyama():
    p = ModelParams(N=60, Pe=0.7, mu=0.5, D_R=2.0, Lambda=10.0)
    s = tr.init_state(p, seed=4)
    sim = tr.Simulation(p, s, seed=9)
    sim.step()
    assert sim.state.step == 1 and sim.time == pytest.approx(p.dt)
    polar = torch.stack([torch.cos(s.theta), torch.sin(s.theta)], -1)[:, None, :]
    expect = s.positions + p.dt * (p.v0 * polar + p.mu * tr.forces(s, p))  # plus sign
    assert float((sim.state.positions - expect).abs().max()) < 1e-13
    # theta += sqrt(2 D_R dt) xi; xi ~ N(0, 1), one per ring
    xi = (sim.state.theta - s.theta) / math.sqrt(2 * p.D_R * p.dt)
    assert abs(float(xi.mean())) < 0.5 and 0.6 < float(xi.std()) < 1.4
    # all particles of a ring share its polarity: the active part is a rigid shift
    sim2 = tr.Simulation(p.replace(Pe=0.0), s, seed=9)
    sim2.step()
    shift = (sim.state.positions - sim2.state.positions) / p.dt
    assert float((shift - p.v0 * polar).abs().max()) < 1e-11


def test_noise_variance_over_many_steps():
    p = ModelParams(N=400, Pe=0.0, D_R=0.5, Lambda_bar=0.0)
    s = tr.init_state(p, seed=0)
    sim = run(p, s, 50, seed=3)
    dth = (sim.state.theta - s.theta).numpy()
    var = dth.var()
    expected = 2 * p.D_R * p.dt * 50  # = 0.5
    assert var == pytest.approx(expected, rel=0.2)  # 400 samples: ~7% standard error


# ---------------------------------------------------------------------- relaxation
def test_isolated_ring_relaxes_to_target_area_and_bonds():
    # two rings far apart (ModelParams needs N >= 2), no activity, no tension
    p = ModelParams(N=2, f=0.5, phi=0.05, Pe=0.0, D_R=1e-12, Lambda_bar=0.0)
    ring = regular_ring(p)
    rng = np.random.default_rng(1)
    pos = np.stack([ring + [-6.0, 0.0], ring + [6.0, 0.0]])
    pos += 0.02 * rng.standard_normal(pos.shape)  # the regular polygon is a saddle
    assert np.linalg.norm(pos, axis=-1).max() < p.R0 - 1.0
    bl0 = bond_lengths(pos)
    assert np.abs(bl0 - p.l0).max() > 0.08  # starts ~10% off (regular 10-gon of area A0)
    sim = run(p, make_state(pos, np.array([1, 2])), 600)
    x = as_numpy(sim.state.positions)
    area = shoelace(x)
    bl = bond_lengths(x)
    # measured after 600 steps: |A/A0 - 1| = 5e-13, |l/l0 - 1| = 8e-12
    assert np.abs(area / p.A0 - 1).max() < 0.01
    assert np.abs(bl / p.l0 - 1).max() < 0.01
    assert (area > 0).all()  # still counter-clockwise
    # no longer the regular polygon: the relaxed ring is elongated (p0 = 4 > 3.6)
    rad = np.linalg.norm(x - x.mean(axis=1, keepdims=True), axis=-1)
    assert np.ptp(rad, axis=1).min() > 0.1


def test_energy_decreases_monotonically_without_activity_and_tension():
    p = ModelParams(N=30, Pe=0.0, D_R=1e-12, Lambda_bar=0.0)
    s = tr.init_state(p, seed=3)
    rng = np.random.default_rng(0)
    x = s.positions.numpy() * 1.03 + 0.1 * rng.standard_normal(s.positions.shape)
    state = make_state(x, s.types.numpy())
    sim = tr.Simulation(p, state, seed=0)
    energies = [total_energy(sim.state, p)]
    sim.run(150, callback=lambda m: energies.append(total_energy(m.state, p)))
    e = np.array(energies)
    de = np.diff(e)
    assert (de <= 1e-12 * e[:-1]).all(), f"energy rose: max dE = {de.max():.3e}"
    assert e[-1] < 0.1 * e[0]  # measured: 206 -> 2.4 in 150 steps, largest dE = -0.019
    assert sim.nlist.n_builds >= 2


# ---------------------------------------------------------------------- reproducibility
def test_same_seed_same_trajectory_bitwise():
    p = ModelParams(N=40, Lambda=10.0)
    s = tr.init_state(p, seed=2)
    a, b = run(p, s, 100, seed=7), run(p, s, 100, seed=7)
    assert torch.equal(a.state.positions, b.state.positions)
    assert torch.equal(a.state.theta, b.state.theta)
    c = run(p, s, 100, seed=8)
    assert not torch.equal(a.state.theta, c.state.theta)
    assert float((a.state.positions - c.state.positions).abs().max()) > 1e-3


def float_diff(params, steps):
    s64 = tr.init_state(params, seed=1, dtype=torch.float64)
    s32 = tr.init_state(params, seed=1, dtype=torch.float32)
    a, b = run(params, s32, steps, seed=5), run(params, s64, steps, seed=5)
    assert a.state.positions.dtype == torch.float32
    dx = float((a.state.positions.double() - b.state.positions).abs().max())
    dth = float((a.state.theta.double() - b.state.theta).abs().max())
    return dx, dth


def test_float32_float64_agree_deterministic():
    # v0 = Pe sigma D_R = 0.4 with negligible noise (D_R = 1e-12)
    p = ModelParams(N=30, Lambda=10.0, Pe=4e11, D_R=1e-12)
    dx, dth = float_diff(p, 100)
    # measured: dx ~ 3e-6, dtheta ~ 4e-6 after 100 steps (float32 rounding of |r| ~ 10)
    assert dx < 1e-4 and dth < 1e-4


def test_float32_float64_agree_with_noise():
    """Same seed, default D_R = 1: the rotational noise must be the same draws in both
    dtypes (measured with float64 draws cast to float32: dx ~ 3e-6 after 100 steps)."""
    p = ModelParams(N=30, Lambda=10.0)
    dx, dth = float_diff(p, 100)
    assert dth < 1e-4, f"theta differs by {dth:.3g} between float32 and float64"
    assert dx < 1e-4, f"positions differ by {dx:.3g} between float32 and float64"


def test_batched_replicas_equal_single_runs():
    plist = [ModelParams(N=30, Lambda=v) for v in (0.1, 1.0, 10.0)]
    batch = tr.init_state(plist[0], seed=20, replicas=3)
    sim = tr.Simulation(plist, batch, seed=100)
    sim.run(100)
    worst = 0.0
    for b, p in enumerate(plist):
        one = run(p, tr.init_state(p, seed=20 + b), 100, seed=100 + b)
        rep = sim.state.replica(b)
        worst = max(worst, float((rep.positions - one.state.positions).abs().max()))
        assert torch.equal(rep.theta, one.state.theta)  # same noise stream per replica
    assert worst < 1e-9  # measured: <= 6e-15 (summation order of padded rows)
    # the replicas really differ (different Lambda and seeds)
    r0, r2 = sim.state.replica(0), sim.state.replica(2)
    assert not torch.equal(r0.types, r2.types)


def test_checkpoint_continuation_bitwise(tmp_path):
    p = ModelParams(N=40, Lambda=10.0)
    s = tr.init_state(p, seed=3)
    a = tr.Simulation(p, s, seed=11)
    a.run(60)
    path = tmp_path / "ckpt.pt"
    torch.save(a.state_dict(), path)  # state_dict rebuilds a's list: same as on load
    a.run(140)
    b = tr.Simulation(p, tr.init_state(p, seed=99), seed=0)  # different everything
    b.load_state_dict(torch.load(path, weights_only=True))
    assert b.state.step == 60
    b.run(140)
    assert b.state.step == a.state.step == 200
    assert torch.equal(a.state.positions, b.state.positions)
    assert torch.equal(a.state.theta, b.state.theta)
    assert b.time == pytest.approx(2.0)
    # the checkpoint is plain data (BytesIO round trip, weights_only)
    buf = io.BytesIO()
    torch.save(b.state_dict(), buf)
    buf.seek(0)
    d = torch.load(buf, weights_only=True)
    assert torch.equal(d["state"]["positions"], b.state.positions)


def test_simulation_rejects_bad_input():
    p = ModelParams(N=20)
    s = tr.init_state(ModelParams(N=21), seed=0)
    with pytest.raises(ValueError, match="N"):
        tr.Simulation(p, s)
    sim = tr.Simulation(p, tr.init_state(p, seed=0))
    with pytest.raises(ValueError, match="steps"):
        sim.run(-1)


# ---------------------------------------------------------------------- README example
def test_readme_example_500_rings_1000_steps():
    p = tr.ModelParams(N=500, Lambda=10.0)
    s = tr.init_state(p, mode="mixed", seed=0, device="cpu", dtype=torch.float32)
    sim = tr.Simulation(p, s, seed=0)
    sim.run(1000)
    st = sim.state
    assert st.step == 1000 and st.positions.dtype == torch.float32
    x = as_numpy(st.positions)
    assert np.isfinite(x).all() and np.isfinite(st.theta.numpy()).all()
    area = shoelace(x)
    dev = np.abs(area / p.A0 - 1)
    # measured (seed 0): all rings counter-clockwise, max |A/A0 - 1| = 0.12, mean 0.035
    assert (area > 0).all()
    assert dev.max() < 0.25 and dev.mean() < 0.06
    rn = np.linalg.norm(x, axis=-1)
    # measured: 3.1% of particles beyond R0, at most 0.38 sigma beyond
    assert (rn > p.R0).mean() < 0.08
    assert (rn - p.R0).max() < 1.0
    # rings stayed whole: measured max |l/l0 - 1| = 0.28
    bl = bond_lengths(x)
    assert np.abs(bl / p.l0 - 1).max() < 0.5


# ---------------------------------------------------------------------- devices
@pytest.mark.parametrize("device", DEVICES)
def test_device_run_matches_cpu(device):
    p = ModelParams(N=40, Lambda=10.0)
    s_cpu = tr.init_state(p, seed=5, dtype=torch.float64)
    s_dev = tr.init_state(p, seed=5, device=device, dtype=torch.float64)
    assert s_dev.positions.device.type == device
    assert torch.equal(s_dev.positions.cpu(), s_cpu.positions)
    f_dev = tr.forces(s_dev, p)
    assert f_dev.device.type == device
    f_cpu = tr.forces(s_cpu, p)
    assert float((f_dev.cpu() - f_cpu).abs().max()) < 1e-10
    e_dev = tr.energy_terms(s_dev, p)
    for k, v in tr.energy_terms(s_cpu, p).items():
        assert float(e_dev[k]) == pytest.approx(float(v), rel=1e-10), k
    # deterministic dynamics (no noise) agree across devices; the run is finite
    q = p.replace(Pe=4e11, D_R=1e-12)
    a, b = run(q, s_dev, 50), run(q, s_cpu, 50)
    assert a.state.positions.device.type == device
    assert float((a.state.positions.cpu() - b.state.positions).abs().max()) < 1e-8
    c = run(p, s_dev.to(dtype=torch.float32), 50, seed=1)
    assert torch.isfinite(c.state.positions).all()
