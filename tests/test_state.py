"""Initial states (MODEL.md, "Initial conditions"), dtypes, seeds, replicas."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from conftest import as_numpy, bond_lengths, shoelace, turn_cross

import torchrings as tr
from torchrings import ModelParams, RingState, init_state, stack_replicas


def lattice_spacing(p: ModelParams) -> float:
    return math.sqrt(2.0 * p.A_r / (p.phi * math.sqrt(3.0)))


def centres(state: RingState) -> np.ndarray:
    return as_numpy(state.positions).mean(axis=1)


def check_hex_sites(c: np.ndarray, a: float) -> None:
    """Assert that the points ``c`` are the ``len(c)`` sites of a hexagonal lattice of
    spacing ``a`` nearest the origin (the lattice reconstructed from the points)."""
    N = len(c)
    r = np.linalg.norm(c, axis=1)
    c0 = c[np.argmin(r)]
    d = np.linalg.norm(c - c0, axis=1)
    nbrs = c[np.abs(d - a) < 1e-9] - c0
    assert len(nbrs) >= 2
    b1 = nbrs[0]
    cosang = nbrs @ b1 / (a * a)
    b2 = nbrs[np.argmin(np.abs(cosang - 0.5))]  # 60 degrees from b1
    assert abs(b1 @ b2 / (a * a) - 0.5) < 1e-9
    coef = np.linalg.solve(np.stack([b1, b2], axis=1), (c - c0).T).T
    assert np.abs(coef - np.round(coef)).max() < 1e-9, "centres are not lattice sites"
    # every other lattice site is at least as far from the centre as the chosen ones
    m = int(np.abs(coef).max()) + 4
    i, j = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1), indexing="ij")
    sites = c0 + i.reshape(-1, 1) * b1 + j.reshape(-1, 1) * b2
    chosen = {tuple(v) for v in np.round(coef).astype(int)}
    ij = np.stack([i.ravel(), j.ravel()], axis=1)
    mask = np.array([tuple(v) not in chosen for v in ij])
    assert mask.sum() == len(ij) - N, "duplicate sites"
    assert r.max() <= np.linalg.norm(sites[mask], axis=1).min() + 1e-9
    # nearest-neighbour distance between centres is the lattice spacing
    dd = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(N) * 1e9
    assert dd.min(axis=1) == pytest.approx(np.full(N, a), rel=1e-12)


@pytest.mark.parametrize("mode", ["mixed", "segregated"])
@pytest.mark.parametrize(("N", "f"), [(500, 0.3), (61, 0.3), (40, 0.2)])
def test_initial_state_as_model_md(mode, N, f):
    p = ModelParams(N=N, f=f)
    s = init_state(p, mode=mode, seed=3)
    assert s.positions.shape == (N, 10, 2) and s.positions.dtype == torch.float64
    assert s.theta.shape == (N,) and s.types.shape == (N,) and s.step == 0
    types = s.types.numpy()
    assert set(types.tolist()) == {1, 2}
    assert (types == 1).sum() == round(f * N)
    x = as_numpy(s.positions)
    # counter-clockwise regular rings of area A0
    assert shoelace(x) == pytest.approx(np.full(N, p.A0), rel=1e-12)
    assert (turn_cross(x) > 0).all()
    bl = bond_lengths(x)
    assert np.ptp(bl, axis=1).max() < 1e-12
    assert bl == pytest.approx(np.full_like(bl, 2 * math.sqrt(
        2 * p.A0 / (10 * math.sin(2 * math.pi / 10))) * math.sin(math.pi / 10)), rel=1e-12)
    # centres on the hexagonal lattice, the N sites nearest the arena centre
    c = centres(s)
    check_hex_sites(c, lattice_spacing(p))
    # randomly rotated: the angle of particle 0 about the centre takes many values
    ang = np.mod(np.arctan2(x[:, 0, 1] - c[:, 1], x[:, 0, 0] - c[:, 0]), 2 * np.pi / 10)
    assert np.unique(np.round(ang, 6)).size > 0.9 * N
    th = s.theta.numpy()
    assert (th >= 0).all() and (th < 2 * np.pi).all() and np.unique(th).size == N
    rc = np.linalg.norm(c, axis=1)
    r1, r2 = rc[types == 1], rc[types == 2]
    if mode == "segregated":
        assert r1.max() <= r2.min() + 1e-9
    else:
        assert r1.max() > r2.min() + 1.0  # type 1 scattered, not a central disc


def test_mixed_types_and_polarity_are_random():
    p = ModelParams(N=500)
    s = init_state(p, seed=0)
    th = s.theta.numpy()
    # uniform theta: |<cos>|, |<sin>| ~ 1/sqrt(2*500) = 0.03
    assert abs(np.cos(th).mean()) < 0.15 and abs(np.sin(th).mean()) < 0.15
    rc = np.linalg.norm(centres(s), axis=1)
    # type-1 rings spread over the arena like type 2 (mean radius within 15%)
    t = s.types.numpy()
    assert rc[t == 1].mean() == pytest.approx(rc[t == 2].mean(), rel=0.15)


@pytest.mark.parametrize("mode", ["mixed", "segregated"])
def test_seed_reproducibility(mode):
    p = ModelParams(N=60)
    a, b, c = (init_state(p, mode=mode, seed=s) for s in (5, 5, 6))
    for key in ("positions", "theta", "types"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key
    assert not torch.equal(a.positions, c.positions)
    assert not torch.equal(a.theta, c.theta)
    if mode == "mixed":
        assert not torch.equal(a.types, c.types)
    else:
        assert torch.equal(a.types, c.types)  # segregated types fixed by the sites


def test_float32_and_float64():
    p = ModelParams(N=50)
    s64 = init_state(p, seed=2, dtype=torch.float64)
    s32 = init_state(p, seed=2, dtype=torch.float32)
    assert s32.positions.dtype == torch.float32 and s32.theta.dtype == torch.float32
    assert s64.positions.dtype == torch.float64 and s64.theta.dtype == torch.float64
    assert s32.types.dtype == torch.int64 and s64.types.dtype == torch.int64
    # the same state, rounded (drawn in float64 and cast)
    assert torch.equal(s32.positions, s64.positions.float())
    assert torch.equal(s32.theta, s64.theta.float())
    assert torch.equal(s32.types, s64.types)
    s = init_state(p, seed=2, dtype="float32")
    assert torch.equal(s.positions, s32.positions)
    with pytest.raises(ValueError, match="dtype"):
        init_state(p, seed=2, dtype=torch.float16)
    with pytest.raises(ValueError, match="mode"):
        init_state(p, mode="random")


@pytest.mark.parametrize("mode", ["mixed", "segregated"])
def test_replicas_equal_single_states(mode):
    p = ModelParams(N=40)
    B = 3
    s = init_state(p, mode=mode, seed=11, replicas=B)
    assert s.n_systems == B and s.positions.shape == (B * 40, 10, 2)
    assert s.system.tolist() == sum(([b] * 40 for b in range(B)), [])
    for b in range(B):
        one = init_state(p, mode=mode, seed=11 + b)
        sl = slice(40 * b, 40 * (b + 1))
        assert torch.equal(s.positions[sl], one.positions)
        assert torch.equal(s.theta[sl], one.theta)
        assert torch.equal(s.types[sl], one.types)
        rep = s.replica(b)
        assert torch.equal(rep.positions, one.positions) and rep.n_systems == 1
    lst = init_state(p, mode=mode, seed=[11, 12, 13])
    assert torch.equal(lst.positions, s.positions)
    st = stack_replicas([init_state(p, mode=mode, seed=11 + b) for b in range(B)])
    assert torch.equal(st.positions, s.positions) and torch.equal(st.system, s.system)


def test_state_dict_roundtrip_weights_only():
    p = ModelParams(N=20)
    s = init_state(p, seed=1, replicas=2, dtype=torch.float32)
    s.step = 17
    buf = io.BytesIO()
    torch.save(s.state_dict(), buf)
    buf.seek(0)
    t = RingState.from_state_dict(torch.load(buf, weights_only=True))
    assert t.step == 17 and t.n_systems == 2
    for key in ("positions", "theta", "types", "system"):
        assert torch.equal(getattr(t, key), getattr(s, key)), key
    assert t.time(p.dt) == pytest.approx(0.17)
    u = s.to(dtype=torch.float64)
    assert u.positions.dtype == torch.float64 and torch.equal(u.positions.float(), s.positions)


def test_public_api_names():
    for name in ("ModelParams", "RingState", "Simulation", "init_state", "force_terms",
                 "forces", "energy_terms", "tension_contacts", "stack_replicas"):
        assert hasattr(tr, name), name


@pytest.mark.parametrize("N", [10_000, 100_000])
def test_hex_sites_fill_the_arena_at_large_N(N: int) -> None:
    """The N nearest sites all lie inside the arena (a too-small index range once put
    the outer rings of 10^4 rings at 198.7 > R0 = 190.25)."""
    from torchrings.state import hex_sites, lattice_spacing

    p = ModelParams(N=N)
    r = np.hypot(*hex_sites(p).T)
    assert r.max() < p.R0 + 0.5 * lattice_spacing(p)  # the N-th site lies at about R0
    assert r.max() > p.R0 - 2 * lattice_spacing(p)
