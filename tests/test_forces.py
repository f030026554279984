"""Forces against -autograd of the energies, the tension against an explicit loop,
and the independent reference vectors of /work/shared/reference.

The per-term tests are parametrized over the registry ``torchrings.forces.TERMS``: a
registered term is checked against ``-autograd`` of its energy, against the O(P^2)
energy of MODEL.md's table (:func:`brute_energies`, which must hold it) and against its
value on the table of all pairs (an O(P^2) search: its range is covered)."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch
from conftest import REFERENCE_DIR, as_numpy, brute_pairs, dense_config, make_state, situations

import torchrings as tr
from torchrings import ModelParams
from torchrings.forces import TERMS, PairData, conservative_terms, pair_data

#: MODEL.md's terms (the registry holds at least these, in this order).
MODEL_TERMS = ("perimeter", "area", "core", "adhesion", "wall", "tension")
CONSERVATIVE = tuple(t.name for t in conservative_terms())
ALL_TERMS = tuple(t.name for t in TERMS)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (b nonzero)."""
    scale = float(b.abs().max())
    assert scale > 0
    return float((a - b).abs().max()) / scale


# ---------------------------------------------------------------------- independent energy
def brute_energies(x: torch.Tensor, params: ModelParams, wall_form: str = "sigma"
                   ) -> dict[str, torch.Tensor]:
    """MODEL.md's energy table written out with an O(P^2) pair sum (differentiable)."""
    p = params
    R, n, _ = x.shape
    bond = x - torch.roll(x, 1, dims=1)
    L = torch.sqrt((bond * bond).sum(-1))
    e_per = 0.5 * p.eps_P * ((L / p.l0 - 1.0) ** 2).sum()
    xn = torch.roll(x, -1, dims=1)
    A = 0.5 * (x[..., 0] * xn[..., 1] - xn[..., 0] * x[..., 1]).sum(-1)
    e_area = 0.5 * p.eps_A * ((A / p.A0 - 1.0) ** 2).sum()
    xf = x.reshape(-1, 2)
    P = xf.shape[0]
    i = torch.arange(P)
    d = xf[:, None, :] - xf[None, :, :]
    r = torch.sqrt((d * d).sum(-1) + torch.eye(P, dtype=x.dtype))  # eye: no sqrt(0)
    same = (i[:, None] // n) == (i[None, :] // n)
    gap = torch.remainder(i[None, :] - i[:, None], n)
    bonded = same & ((gap == 1) | (gap == n - 1))
    upper = i[:, None] < i[None, :]
    s = r / p.sigma - 1.0
    core = upper & ~bonded & (r <= p.sigma)
    adh = upper & ~same & (r > p.sigma) & (r <= p.l_adh)
    e_core = (0.5 * p.eps_c * s**2)[core].sum()
    e_adh = (0.5 * p.eps_adh * s**2)[adh].sum()
    rn = torch.sqrt((x * x).sum(-1))
    over = torch.clamp(rn - p.R0, min=0.0)
    if wall_form == "sigma":
        e_wall = 0.5 * p.F_w * p.sigma * ((over / p.sigma) ** 2).sum()
    else:  # the paper's literal wall: force -F_w (|r|/R0 - 1) rhat
        e_wall = 0.5 * p.F_w * p.R0 * ((over / p.R0) ** 2).sum()
    return {"perimeter": e_per, "area": e_area, "core": e_core, "adhesion": e_adh,
            "wall": e_wall}


def neg_grad(energy: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    (g,) = torch.autograd.grad(energy, x, retain_graph=True)
    return -g


# ---------------------------------------------------------------------- configuration
def test_dense_configuration_covers_every_situation(dense_params, dense_state, dense_state_2):
    for state in (dense_state, dense_state_2):
        sit = situations(dense_params, state)
        assert sit["overlap_other"] >= 10, sit          # core overlap between rings
        assert sit["overlap_same_ring"] >= 3, sit       # core overlap inside a ring
        assert sit["adhesion_pairs"] >= 30, sit         # sigma < r <= l_adh
        assert sit["non_convex_rings"] >= 5, sit        # reflex vertices
        assert sit["beyond_wall"] >= 20, sit            # |r| > R0
        assert sit["wall_band_inside"] >= 5, sit        # R0 - sigma/2 <= |r| <= R0
        assert sit["inverted_rings"] == 0, sit


# ---------------------------------------------------------------------- the registry
def test_registry_holds_the_model_md_terms():
    names = [t.name for t in TERMS]
    assert len(set(names)) == len(names)
    assert [k for k in names if k in MODEL_TERMS] == list(MODEL_TERMS)
    assert set(CONSERVATIVE) >= set(MODEL_TERMS) - {"tension"}
    for t in TERMS:
        for name in t.params:
            assert name in ModelParams.field_names(), (t.name, name)
        if t.pair_range is not None:
            assert t.pair_range in ModelParams.field_names(), t.name


# ---------------------------------------------------------------------- autograd
@pytest.mark.parametrize("term", CONSERVATIVE)
@pytest.mark.parametrize("wall_form", ["sigma", "literal"])
@pytest.mark.parametrize("which", ["dense_state", "dense_state_2"])
def test_forces_equal_minus_autograd(which, wall_form, term, dense_params, request):
    p = dense_params.replace(wall_form=wall_form)
    state = request.getfixturevalue(which)
    f = tr.force_terms(state, p)
    x = state.positions.clone().requires_grad_()
    e = tr.energy_terms(state, p, positions=x)
    assert set(e) == set(CONSERVATIVE)
    x2 = state.positions.clone().requires_grad_()
    eb = brute_energies(x2, p, wall_form)
    assert f[term].shape == state.positions.shape
    assert f[term].dtype == torch.float64
    g = neg_grad(e[term], x)
    gb = neg_grad(eb[term], x2)
    assert float(gb.abs().max()) > 0, term  # every term is active here
    assert rel_err(f[term], g) < 1e-10, term
    # and against the independent O(P^2) energy of the MODEL.md table
    assert rel_err(f[term], gb) < 1e-10, term
    assert float(e[term].detach()) == pytest.approx(float(eb[term].detach()), rel=1e-12), term


def all_pairs(state) -> PairData:
    """Every non-bonded pair of ``state`` (an O(P^2) table: no range at all)."""
    x = as_numpy(state.positions).reshape(-1, 2)
    ok = brute_pairs(x, float("inf"), state.n_per_ring)
    P = ok.shape[0]
    table = torch.full((P, max(int(ok.sum(1).max()), 1)), P, dtype=torch.int64)
    for i in range(P):
        js = np.nonzero(ok[i])[0]
        table[i, :len(js)] = torch.from_numpy(js)
    return pair_data(table, state.types, state.n_per_ring)


@pytest.mark.parametrize("term", ALL_TERMS)
@pytest.mark.parametrize("which", ["dense_state", "dense_state_2"])
def test_terms_on_all_pairs_equal_the_neighbour_table(which, term, dense_params, request):
    """Each term on the table of all pairs equals its value on the neighbour table (whose
    radius is ``params.cutoff``, the largest registered range): nothing is cut off."""
    state = request.getfixturevalue(which)
    full = all_pairs(state)
    f = tr.force_terms(state, dense_params)[term]
    fa = tr.force_terms(state, dense_params, pairs=full)[term]
    assert float(fa.abs().max()) > 0, term
    assert rel_err(f, fa) < 1e-12, term
    if term in CONSERVATIVE:
        e = float(tr.energy_terms(state, dense_params)[term])
        ea = float(tr.energy_terms(state, dense_params, pairs=full)[term])
        assert e == pytest.approx(ea, rel=1e-12), term


def test_literal_wall_differs_from_sigma_wall(dense_params, dense_state):
    fs = tr.force_terms(dense_state, dense_params)["wall"]
    fl = tr.force_terms(dense_state, dense_params.replace(wall_form="literal"))["wall"]
    # literal force is sigma/R0 times the sigma-normalised one
    assert rel_err(fl, fs * dense_params.sigma / dense_params.R0) < 1e-12
    assert float(fs.abs().max()) > 5 * float(fl.abs().max())


def test_forces_is_sum_of_terms(dense_params, dense_state):
    f = tr.force_terms(dense_state, dense_params)
    total = sum(f[k] for k in ALL_TERMS)
    assert rel_err(tr.forces(dense_state, dense_params), total) < 1e-13


# ---------------------------------------------------------------------- tension
def test_tension_uniform_equals_minus_autograd_of_lambda_perimeter(dense_params, dense_state):
    lam = 2.5
    # every contact (either type, or the wall) contributes Lambda_bar: Lambda_i uniform
    p = dense_params.replace(Lambda=1.0, Lambda_bar=lam, Lambda_1M_ratio=1.0,
                             Lambda_2M_ratio=1.0)
    lam_i, count = tr.tension_contacts(dense_state, p)
    full = (count > 0).all(dim=1)  # rings whose every particle has a contact
    assert int(full.sum()) >= 4
    assert torch.allclose(lam_i[full], torch.full_like(lam_i[full], lam), rtol=1e-15)
    x = dense_state.positions.clone().requires_grad_()
    bond = x - torch.roll(x, 1, dims=1)
    perim = torch.sqrt((bond * bond).sum(-1)).sum(-1)
    g = neg_grad(lam * perim[full].sum(), x)
    ft = tr.force_terms(dense_state, p)["tension"]
    assert rel_err(ft[full], g[full]) < 1e-12
    # a ring with a contact-free particle is *not* a gradient flow of lam * perimeter
    partial = ~full & (count > 0).any(dim=1)
    if partial.any():
        gp = neg_grad(lam * perim[partial].sum(), x)
        assert rel_err(ft[partial], gp[partial]) > 1e-3


def loop_tension(x: np.ndarray, types: np.ndarray, p: ModelParams):
    """MODEL.md's contact-averaged tension, one particle at a time."""
    R, n, _ = x.shape
    lam_ab = {(1, 1): p.Lambda_bar, (2, 2): p.Lambda_bar,
              (1, 2): p.Lambda * p.Lambda_bar, (2, 1): p.Lambda * p.Lambda_bar,
              (1, "M"): p.Lambda_1M_ratio * p.Lambda_bar,
              (2, "M"): p.Lambda_2M_ratio * p.Lambda_bar}
    lam = np.zeros((R, n))
    count = np.zeros((R, n), dtype=np.int64)
    kinds = np.zeros((R, n, 3), dtype=np.int64)  # contacts with type 1, type 2, wall
    force = np.zeros((R, n, 2))
    for j in range(R):
        a = int(types[j])
        for i in range(n):
            contrib = []
            for k in range(R):
                if k == j:
                    continue
                for m in range(n):
                    if math.dist(x[j, i], x[k, m]) <= p.l_Lambda:
                        contrib.append(lam_ab[(a, int(types[k]))])
                        kinds[j, i, int(types[k]) - 1] += 1
            if p.R0 - math.hypot(*x[j, i]) <= p.sigma / 2:
                contrib.append(lam_ab[(a, "M")])
                kinds[j, i, 2] += 1
            count[j, i] = len(contrib)
            lam[j, i] = sum(contrib) / len(contrib) if contrib else 0.0
            prev_, here, next_ = x[j, (i - 1) % n], x[j, i], x[j, (i + 1) % n]
            l_i, l_next = here - prev_, next_ - here
            force[j, i] = lam[j, i] * (l_next / np.linalg.norm(l_next)
                                       - l_i / np.linalg.norm(l_i))
    return lam, count, kinds, force


@pytest.mark.parametrize(("which", "Lambda", "ratio_2M"),
                         [("dense_state", 10.0, 0.0), ("dense_state_2", 0.1, 3.0)])
def test_tension_contact_average_equals_explicit_loop(dense_params, request, which,
                                                      Lambda, ratio_2M):
    p = dense_params.replace(Lambda=Lambda, Lambda_2M_ratio=ratio_2M)
    state = request.getfixturevalue(which)
    x, types = as_numpy(state.positions), state.types.numpy()
    lam, count, kinds, force = loop_tension(x, types, p)
    # the situations this test is about are present
    t = types[:, None]
    wall = kinds[..., 2] > 0
    assert (wall & (t == 1)).sum() >= 3 and (wall & (t == 2)).sum() >= 3
    assert (wall & (kinds[..., 0] + kinds[..., 1] > 0)).sum() >= 3  # wall + particles
    mixed = (kinds[..., 0] > 0) & (kinds[..., 1] > 0)  # both types in one average
    assert mixed.sum() >= 5
    assert ((t == 1) & (kinds[..., 1] > 0)).sum() >= 5  # type 1 touching type 2
    assert ((t == 2) & (kinds[..., 0] > 0)).sum() >= 5  # type 2 touching type 1
    assert (count == 0).sum() >= 1  # contact-free particles get Lambda_i = 0
    lam_t, count_t = tr.tension_contacts(state, p)
    assert np.array_equal(count_t.numpy().astype(np.int64), count)
    assert np.abs(lam_t.numpy() - lam).max() <= 1e-13 * np.abs(lam).max()
    ft = tr.force_terms(state, p)["tension"]
    assert rel_err(ft, torch.tensor(force)) < 1e-12
    assert float(ft.abs().max()) > 1.0


# ---------------------------------------------------------------------- reference vectors
def load_reference(case: str):
    with open(os.path.join(REFERENCE_DIR, "reference.json")) as fh:
        meta = json.load(fh)[case]
    data = np.load(os.path.join(REFERENCE_DIR, f"{case}.npz"))
    return meta, data


@pytest.mark.parametrize("case", ["dense_mixed_L10", "dense_mixed_L0.1"])
def test_reference_vectors(case):
    meta, z = load_reference(case)
    p = ModelParams(**meta["model"])
    assert p.R0 == pytest.approx(meta["R0"], rel=1e-14)
    state = make_state(z["pos"], z["types"])
    f = tr.force_terms(state, p)
    conservative = sum(f[k] for k in CONSERVATIVE)
    assert rel_err(conservative, torch.tensor(z["force_conservative"])) < 1e-12
    assert rel_err(f["tension"], torch.tensor(z["force_tension"])) < 1e-12
    lam, count = tr.tension_contacts(state, p)
    assert np.array_equal(count.numpy().astype(np.int64), z["n_contacts"])
    assert np.abs(lam.numpy() - z["Lambda_i"]).max() <= 1e-12 * np.abs(z["Lambda_i"]).max()
    e = tr.energy_terms(state, p)
    for term, value in meta["energies"].items():
        assert float(e[term]) == pytest.approx(value, rel=1e-12), term
    total = tr.forces(state, p)
    ref_total = torch.tensor(z["force_conservative"] + z["force_tension"])
    assert rel_err(total, ref_total) < 1e-12


# ---------------------------------------------------------------------- batched / float32
def test_batched_forces_equal_single(dense_params):
    states = [dense_config(dense_params, seed=s) for s in (0, 1, 2)]
    batch = tr.stack_replicas(states)
    plist = [dense_params.replace(Lambda=v) for v in (0.1, 1.0, 10.0)]
    fb = tr.force_terms(batch, plist)
    eb = tr.energy_terms(batch, plist)
    n = dense_params.N
    e_sum = {k: 0.0 for k in CONSERVATIVE}
    for b, (s, p) in enumerate(zip(states, plist, strict=True)):
        f1 = tr.force_terms(s, p)
        for k, v in tr.energy_terms(s, p).items():
            e_sum[k] += float(v)
        for term in f1:
            assert rel_err(fb[term][b * n:(b + 1) * n], f1[term]) < 1e-13, (b, term)
    for k in CONSERVATIVE:
        assert float(eb[k]) == pytest.approx(e_sum[k], rel=1e-12), k


def test_float32_forces_close_to_float64(dense_params, dense_state):
    f64 = tr.force_terms(dense_state, dense_params)
    f32 = tr.force_terms(dense_state.to(dtype=torch.float32), dense_params)
    for term in f64:
        assert f32[term].dtype == torch.float32
        # measured: <= 3.6e-6 relative (area term largest)
        assert rel_err(f32[term].double(), f64[term]) < 1e-4, term


@pytest.mark.parametrize("which", ["dense_state", "dense_state_2"])
def test_distances_alone_equal_the_separations_and_keep_the_energies(which, dense_params,
                                                                     request):
    """``Geometry.distances`` (one gather per coordinate plane, what the energies read)
    equals the ``r_ik`` of the ``(P, K, 2)`` separations bit for bit, sentinel slots
    included, and is reused once the separations exist."""
    from torchrings.forces import (
        Geometry,
        build_pairs,
        coefficients,
        gather_distances,
        gather_separations,
    )

    state = request.getfixturevalue(which)
    pairs = build_pairs(state, dense_params.cutoff + 0.5)
    for dtype in (torch.float64, torch.float32):
        x = state.positions.to(dtype)
        d, r = gather_separations(x, pairs.table)
        r_alone = gather_distances(x, pairs.table)
        assert torch.equal(r_alone, r)
        real = pairs.table < x.shape[0] * x.shape[1]
        assert int(real.sum()) > x.shape[0] * x.shape[1]  # a dense table, not a toy
        assert float(r[real].min()) < dense_params.sigma < float(r[real].max())
    c = coefficients(dense_params, state.n_systems, state.device, state.dtype)
    g = Geometry(state.positions, state.types, state.system, pairs, c)
    _ = g.separations
    assert g.distances is g.separations[1]
